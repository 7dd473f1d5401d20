"""The resumable fit loop (stereo_unc.training.resumable.run_fit): with ``ema`` what is scored and kept is the
moving average of the weights, and an interrupted fit resumes to the same average as an uninterrupted one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stereo_unc.training.resumable import run_fit

TARGET = torch.tensor([[2.0, -1.0]])


def _fit(ckpt: Path, max_steps: int, ema: float) -> tuple[torch.nn.Module, object, list[torch.Tensor]]:
    """A 2-weight linear model fitted by SGD towards TARGET, scored every step; ``iterates``: the weights each
    step starts from."""
    torch.manual_seed(0)
    m = torch.nn.Linear(2, 1, bias=False)
    opt = torch.optim.SGD(m.parameters(), lr=0.3)
    rng = np.random.default_rng(0)
    iterates: list[torch.Tensor] = []

    def loss(step: int) -> torch.Tensor:
        x = torch.from_numpy(rng.normal(size=(4, 2)).astype(np.float32))
        out = ((m(x) - x @ TARGET.T) ** 2).mean()
        iterates.append(m.weight.detach().clone())  # the weights this step starts from (after the step before)
        return out

    def evaluate(step: int, hist: list[dict]) -> float:
        sc = -float(((m.weight - TARGET) ** 2).sum())
        hist.append({"step": step, "score": sc})
        return sc

    run = run_fit(m, opt, rng, loss, evaluate, max_steps=max_steps, budget_s=60.0, select_every=1, ckpt=ckpt,
                  plan="p", ema=ema)
    return m, run, iterates


def test_ema_keeps_the_moving_average_of_the_iterates(tmp_path: Path) -> None:
    """Scores are those of avg_k = 0.5 avg_(k-1) + 0.5 w_k (w_k: the optimiser's weights after step k, the same
    trajectory as a fit without averaging), and the kept weights are the best-scoring average."""
    _, _, it = _fit(tmp_path / "raw.pt", 9, 0.0)  # it[k]: the weights after step k, k = 0 .. 8
    m, run, _ = _fit(tmp_path / "avg.pt", 8, 0.5)
    avgs = [it[0]]
    for w in it[1:9]:
        avgs.append(0.5 * avgs[-1] + 0.5 * w)
    want = [-float(((a - TARGET) ** 2).sum()) for a in avgs]
    assert [h["score"] for h in run.history] == pytest.approx(want, abs=1e-6)
    assert run.best_step == int(np.argmax(want))
    assert torch.allclose(m.weight, avgs[run.best_step], atol=1e-6)
    assert not torch.allclose(avgs[run.best_step], it[run.best_step])  # the average, not the iterate


def test_ema_resumes_to_the_same_average(tmp_path: Path) -> None:
    whole, run_w, _ = _fit(tmp_path / "whole.pt", 12, 0.9)
    _fit(tmp_path / "split.pt", 6, 0.9)
    resumed, run_r, _ = _fit(tmp_path / "split.pt", 12, 0.9)
    assert run_r.steps == run_w.steps == 12 and run_r.best_step == run_w.best_step
    assert torch.equal(resumed.weight, whole.weight)
    assert [h["score"] for h in run_r.history] == [h["score"] for h in run_w.history]


def test_ema_out_of_range_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="ema"):
        _fit(tmp_path / "x.pt", 2, 1.0)
