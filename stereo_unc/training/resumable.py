"""A budgeted, resumable, selected fit: what every fit of ``stereo-unc adapt`` runs (the cue head,
stereo_unc.training.adapt.fit_head; the refinement, stereo_unc.training.adapt_refine.fit_refine).

One step = one optimiser step on ``loss(step)`` (steps count from 1). Every ``select_every`` steps ``evaluate()``
scores the module on the selection pairs (higher is better; NaN = not eligible) and the best state so far is kept;
the starting state is step 0. The fit stops after ``max_steps`` steps or ``budget_s`` seconds of fitting in all
(time spent before an interrupt counts), checkpointing every ``checkpoint_seconds``: a checkpoint of the same
``plan`` resumes the module, the optimiser, the step, the history, the best state and both random generators.

``ema > 0``: what is scored and kept is not the optimiser's iterate but an exponential moving average of it
(Polyak averaging: ``avg <- ema * avg + (1 - ema) * weights`` after every step, from the starting state), which
smooths out the step-to-step jitter of a small-batch fit; the average is checkpointed with the rest.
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
            progress: Progress | None = None, log: Log | None = None, ema: float = 0.0) -> FitRun:
    """Fit ``module`` (module docstring) and leave it in its best state (with no ``evaluate``: its last, or the
    average's), in eval mode. ``evaluate(step, history)`` appends its own entry to ``history`` and returns the
    score."""
    from stereo_unc.io.checkpoint import save_atomic

    if not 0.0 <= ema < 1.0:
        raise ValueError(f"ema must be in [0, 1), got {ema}")
    step, hist, spent = 0, [], 0.0
    best: tuple[float, dict[str, torch.Tensor], int] | None = None

    def snapshot() -> dict[str, torch.Tensor]:
        return {n: v.detach().clone() for n, v in module.state_dict().items()}

    avg = snapshot() if ema else None
    if ckpt.is_file():
        st = torch.load(ckpt, map_location="cpu", weights_only=True)
        if st.get("plan") == plan and "module" in st:
            module.load_state_dict(st["module"])
            opt.load_state_dict(st["opt"])
            step, hist, spent = int(st["step"]), json.loads(st["hist"]), float(st["spent"])
            best = (float(st["best_sel"]), st["best"], int(st["best_step"]))
            if avg is not None:
                avg = st["ema"]
            rng.bit_generator.state = json.loads(st["rng"])
            torch.set_rng_state(st["torch_rng"])
            if log:
                log(f"resumed the {phase} at step {step} ({spent / 60:.1f} min spent)")

    def kept() -> dict[str, torch.Tensor]:
        """A copy of the state a step keeps: the average with ``ema``, else the module's."""
        return snapshot() if avg is None else {n: v.clone() for n, v in avg.items()}

    def scored() -> float:
        """The score of the state a step keeps (the module runs the average for it with ``ema``)."""
        live = None
        if avg is not None:
            live = snapshot()
            module.load_state_dict(avg)
        module.eval()
        with torch.no_grad():
            sc = evaluate(step, hist) if evaluate else float("nan")
        if live is not None:
            module.load_state_dict(live)
        module.train()
        return sc

    def average() -> None:
        if avg is None:
            return
        with torch.no_grad():
            for n, v in module.state_dict().items():
                if v.dtype.is_floating_point:
                    avg[n].mul_(ema).add_(v.detach(), alpha=1.0 - ema)
                else:
                    avg[n].copy_(v)

    if best is None:
        best = (scored(), kept(), 0)
    t0, last_ck = time.time() - spent, time.time()
    budget = max(budget_s, 1.0)

    def save() -> None:
        save_atomic({"plan": plan, "module": module.state_dict(), "opt": opt.state_dict(), "step": step,
                     "hist": json.dumps(hist), "spent": time.time() - t0, "best_sel": best[0], "best": best[1],
                     "best_step": best[2], "rng": json.dumps(rng.bit_generator.state),
                     "torch_rng": torch.get_rng_state(), **({"ema": avg} if avg is not None else {})}, ckpt)

    module.train()
    while step < max_steps and time.time() - t0 < budget:
        step += 1
        opt.zero_grad()
        total = loss(step)
        total.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), clip)
        opt.step()
        average()
        if evaluate and step % select_every == 0:
            sel = scored()
            if log and hist:
                log(json.dumps(hist[-1]))
            if sel > best[0]:  # an ineligible step (NaN) never replaces the best
                best = (sel, kept(), step)
        if time.time() - last_ck > checkpoint_seconds:
            save()
            last_ck = time.time()
        if progress:
            progress(phase, min(time.time() - t0, budget), budget)
    if evaluate is None:
        best = (float("nan"), kept(), step)
    save()
    module.load_state_dict(best[1])
    module.eval()
    return FitRun(step, best[2], best[0], hist, round((time.time() - t0) / 60, 2))
