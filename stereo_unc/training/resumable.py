"""A budgeted, resumable, selected fit: what every fit of ``stereo-unc adapt`` runs (the cue head,
stereo_unc.training.adapt.fit_head; the refinement, stereo_unc.training.adapt_refine.fit_refine).

One step = one optimiser step on ``loss(step)`` (steps count from 1). Every ``select_every`` steps ``evaluate()``
scores the module on the selection pairs (higher is better; NaN = not eligible) and the best state so far is kept;
the starting state is step 0. The fit stops after ``max_steps`` steps or ``budget_s`` seconds of fitting in all
(time spent before an interrupt counts), checkpointing every ``checkpoint_seconds``: a checkpoint of the same
``plan`` resumes the module, the optimiser, the step, the history, the best state and both random generators.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

Progress = Callable[[str, float, float], None]
Log = Callable[[str], None]


@dataclass
class FitRun:
    """What one fit did: steps, the chosen step, its selection score, the history of ``evaluate()`` (each entry
    a dict with ``step``) and the minutes spent fitting."""

    steps: int
    best_step: int
    best_selection: float
    history: list[dict[str, Any]] = field(default_factory=list)
    fit_minutes: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"steps": self.steps, "best_step": self.best_step, "best_selection": self.best_selection,
                "history": self.history, "fit_minutes": self.fit_minutes}


def run_fit(module: torch.nn.Module, opt: torch.optim.Optimizer, rng: np.random.Generator,
            loss: Callable[[int], torch.Tensor], evaluate: Callable[[int, list[dict[str, Any]]], float] | None, *,
            max_steps: int, budget_s: float, select_every: int, ckpt: Path, plan: str,
            checkpoint_seconds: float = 60.0, clip: float = 5.0, phase: str = "fit",
            progress: Progress | None = None, log: Log | None = None) -> FitRun:
    """Fit ``module`` (module docstring) and leave it in its best state (with no ``evaluate``: its last), in eval
    mode. ``evaluate(step, history)`` appends its own entry to ``history`` and returns the score."""
    from stereo_unc.io.checkpoint import save_atomic

    step, hist, spent = 0, [], 0.0
    best: tuple[float, dict[str, torch.Tensor], int] | None = None
    if ckpt.is_file():
        st = torch.load(ckpt, map_location="cpu", weights_only=True)
        if st.get("plan") == plan and "module" in st:
            module.load_state_dict(st["module"])
            opt.load_state_dict(st["opt"])
            step, hist, spent = int(st["step"]), json.loads(st["hist"]), float(st["spent"])
            best = (float(st["best_sel"]), st["best"], int(st["best_step"]))
            rng.bit_generator.state = json.loads(st["rng"])
            torch.set_rng_state(st["torch_rng"])
            if log:
                log(f"resumed the {phase} at step {step} ({spent / 60:.1f} min spent)")

    def snapshot() -> dict[str, torch.Tensor]:
        return {n: v.detach().clone() for n, v in module.state_dict().items()}

    def scored() -> float:
        module.eval()
        with torch.no_grad():
            sc = evaluate(step, hist) if evaluate else float("nan")
        module.train()
        return sc

    if best is None:
        best = (scored(), snapshot(), 0)
    t0, last_ck = time.time() - spent, time.time()
    budget = max(budget_s, 1.0)

    def save() -> None:
        save_atomic({"plan": plan, "module": module.state_dict(), "opt": opt.state_dict(), "step": step,
                     "hist": json.dumps(hist), "spent": time.time() - t0, "best_sel": best[0], "best": best[1],
                     "best_step": best[2], "rng": json.dumps(rng.bit_generator.state),
                     "torch_rng": torch.get_rng_state()}, ckpt)

    module.train()
    while step < max_steps and time.time() - t0 < budget:
        step += 1
        opt.zero_grad()
        total = loss(step)
        total.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), clip)
        opt.step()
        if evaluate and step % select_every == 0:
            sel = scored()
            if log and hist:
                log(json.dumps(hist[-1]))
            if sel > best[0]:  # an ineligible step (NaN) never replaces the best
                best = (sel, snapshot(), step)
        if time.time() - last_ck > checkpoint_seconds:
            save()
            last_ck = time.time()
        if progress:
            progress(phase, min(time.time() - t0, budget), budget)
    if evaluate is None:
        best = (float("nan"), snapshot(), step)
    save()
    module.load_state_dict(best[1])
    module.eval()
    return FitRun(step, best[2], best[0], hist, round((time.time() - t0) / 60, 2))
