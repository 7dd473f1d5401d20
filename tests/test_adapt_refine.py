"""adapt's refinement stage (stereo_unc.training.adapt_refine): it trains on exactly the maps ``predict`` builds,
lowers the error it is fitted on, keeps the base refinement when no step is better, and resumes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stereo_unc.training import adapt as A
from stereo_unc.training import adapt_refine as R


@pytest.fixture(scope="module")
def cached() -> tuple[object, list[object]]:
    """The default model and three synthetic pairs cached as adapt caches them (with the refinement's inputs)."""
    from stereo_unc.data.synthetic import SynthConfig, render_pair
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.cue_fit import cache_scene
    from stereo_unc.weights import LoadedWeights

    torch.set_num_threads(1)
    lw, model = A.base_model("default")
    pr = Predictor(loaded=LoadedWeights(A.unblended(model), "t", lw.sha256, "t"))
    out = []
    for i in range(3):
        s = render_pair(10 + i, SynthConfig(height=64, width=120, max_disp=20.0))
        out.append(cache_scene(pr, s["left"], s["right"], s["disp"], 32, A.KIND, f"p{i}", refine_inputs=True))
    return model, out


def test_cached_inputs_reproduce_the_predictors_refinement(cached: tuple) -> None:
    """gamma from the cached refine_in through the refinement is the unblended predictor's disparity: the stage
    trains on the maps inference builds."""
    model, scenes = cached
    for s in scenes:
        assert s.refine_in is not None and s.refine_in.shape[1:] == s.gamma.shape
        g = np.minimum(R.gamma_full(model, s), 32.0)
        assert np.abs(g - s.gamma).max() < 0.05  # float16 cache of the inputs


def _copy(model: object) -> object:
    import copy

    return copy.deepcopy(model)


def test_fit_lowers_the_training_error_and_resumes(cached: tuple, tmp_path: Path) -> None:
    model, scenes = cached
    m = _copy(model)
    before = R.pooled_errors(m, scenes)["epe"]
    cfg = R.RefineConfig(lr=1e-3, batch=2, crop_h=48, crop_w=96, select_every=5, max_steps=10, ema=0.0)
    ck = tmp_path / "refine.pt"
    logs: list[str] = []
    run = R.fit_refine(m, scenes, scenes, cfg, ck, "plan", 120.0, log=logs.append)
    assert run.steps == 10 and ck.is_file() and [h["step"] for h in run.history] == [0, 5, 10]
    after = R.pooled_errors(m, scenes)["epe"]
    assert run.best_step > 0 and after < before  # selected on the pairs it is fitted on: must improve
    m2 = _copy(model)
    cfg2 = R.RefineConfig(lr=1e-3, batch=2, crop_h=48, crop_w=96, select_every=5, max_steps=15, ema=0.0)
    run2 = R.fit_refine(m2, scenes, scenes, cfg2, ck, "plan", 120.0, log=logs.append)
    assert run2.steps == 15 and any("resumed the refine at step 10" in x for x in logs)


def test_no_eligible_step_keeps_the_base_refinement(cached: tuple, tmp_path: Path) -> None:
    """With a learning rate that wrecks the U-Net, no step beats step 0 on the selection pairs: the base
    refinement's weights come back unchanged."""
    model, scenes = cached
    m = _copy(model)
    ref = {n: v.clone() for n, v in m.refine.state_dict().items()}
    cfg = R.RefineConfig(lr=1.0, batch=1, crop_h=48, crop_w=96, select_every=2, max_steps=4)
    run = R.fit_refine(m, scenes[:2], scenes[2:], cfg, tmp_path / "r.pt", "p", 120.0)
    assert run.best_step == 0
    assert all(torch.equal(v, ref[n]) for n, v in m.refine.state_dict().items())


def test_scenes_without_refinement_inputs_are_refused(cached: tuple, tmp_path: Path) -> None:
    from dataclasses import replace

    model, scenes = cached
    with pytest.raises(ValueError, match="no refinement inputs"):
        R.fit_refine(model, [replace(scenes[0], refine_in=None)], [], R.RefineConfig(), tmp_path / "x.pt", "p", 1.0)


def test_adapt_runs_the_refinement_stage_and_exports_what_it_chose(tmp_path: Path) -> None:
    """Six pairs (4 fit, 1 select, 1 held out): adapt fine-tunes the refinement first, and the candidate weights
    hold the refinement it chose (the base's when step 0 won); with no selection pair there is no stage."""
    import functools

    from stereo_unc.data.synthetic import SynthConfig, render_pair
    from stereo_unc.evaluation.dataset_spec import DatasetSpec, open_samples
    from stereo_unc.io.checkpoint import load_safely
    from stereo_unc.io.images import write_png
    from stereo_unc.io.pfm import write_pfm

    torch.set_num_threads(1)
    d = tmp_path / "pairs"
    for sub in ("left", "right", "gt"):
        (d / sub).mkdir(parents=True)
    for i in range(6):
        s = render_pair(20 + i, SynthConfig(height=64, width=112, max_disp=16.0))
        write_png(d / "left" / f"p{i}.png", s["left"])
        write_png(d / "right" / f"p{i}.png", s["right"])
        write_pfm(d / "gt" / f"p{i}.pfm", s["disp"].astype(np.float32))
    samples = open_samples(DatasetSpec("generic", d, left="left/*.png", right="right/*.png", gt="gt/*.pfm"))
    out = tmp_path / "cam.pt"
    logs: list[str] = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(A, "MIN_FIT_SECONDS", 3.0)
        mp.setattr(A, "calibrate", functools.partial(A.calibrate, pixels=400))
        res = A.adapt(samples, out, A.AdaptConfig(minutes=0.02), "generic", keep_state=True, log=logs.append)
    ref = res.report["refine"]
    assert ref is not None and ref["history"][0]["step"] == 0 and res.report["split"]["select"] == ["p4"]
    cand = res.out if res.written else Path(res.info["candidate"])
    state = load_safely(cand)["state_dict"]
    _, base = A.base_model("default")
    same = all(torch.equal(state["refine." + n], v) for n, v in base.refine.state_dict().items())
    assert same == (ref["best_step"] == 0)
    # the base's refinement ensemble stays only with the base's refinement (its members were fitted from it)
    members = load_safely(cand)["model_config"].get("members", 0)
    assert members == (base.cfg.members if same else 0)
    assert any(n.startswith("members.") for n in state) == bool(members)
    assert res.report["fit"]["steps"] >= 1
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(A, "MIN_FIT_SECONDS", 1.0)
        mp.setattr(A, "calibrate", functools.partial(A.calibrate, pixels=400))
        res3 = A.adapt(samples[:4], tmp_path / "c3.pt", A.AdaptConfig(minutes=0.01), "generic", log=logs.append)
    assert res3.report["refine"] is None and any("no refinement stage" in m for m in logs)
