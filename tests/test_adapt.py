"""``stereo-unc adapt``: the split rule, one-line refusals, resume, no write when worse, and that the written
weights + record load through ``predict --weights`` and ``weights show``."""

from __future__ import annotations

import functools
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from stereo_unc.errors import DatasetError, OptionError
from stereo_unc.training import adapt as A


def _main(args: list[str]) -> int:
    from stereo_unc.cli.app import main

    try:
        main(args)
    except SystemExit as e:
        return int(e.code or 0)
    return 0


def test_split_rule_every_fourth_held_out_and_selection_from_the_rest() -> None:
    names = [f"p{i}" for i in range(9)]
    sp = A.split_pairs(names)
    assert sp.held == [3, 7]
    rest = [0, 1, 2, 4, 5, 6, 8]
    assert sp.select == [rest[3]]
    assert sorted(sp.fit + sp.select + sp.held) == list(range(9))
    named = A.split_pairs(names, val=("p0", "p8"))
    assert named.held == [0, 8] and 0 not in named.fit + named.select


def test_split_refuses_too_few_pairs_and_unknown_names() -> None:
    with pytest.raises(DatasetError, match="at least 3 pairs"):
        A.split_pairs(["a", "b"])
    with pytest.raises(OptionError, match="not in the dataset"):
        A.split_pairs(["a", "b", "c"], val=("zz",))
    with pytest.raises(DatasetError, match="2 pairs to fit"):
        A.split_pairs(["a", "b", "c"], val=("a", "b"))


def test_verdict_says_worse_when_epe_rises() -> None:
    base = {"summary": {"EPE": 1.0, "bad-3": 5.0}}
    ok, text = A.verdict(base, {"summary": {"EPE": 1.1, "bad-3": 4.0}})
    assert not ok and "WORSE" in text
    ok, text = A.verdict(base, {"summary": {"EPE": 0.9, "bad-3": 4.0}})
    assert ok and "better" in text


def _scene(rng: np.random.Generator, name: str) -> object:
    from stereo_unc.training.cue_fit import CachedScene

    h, w = 24, 40
    gt = rng.uniform(2, 10, (h, w)).astype(np.float32)
    cues = rng.normal(size=(6, h, w)).astype(np.float16)
    cues[4] = 1.0  # SGBM's validity cue (cue_fit.CUE_VALID)
    return CachedScene(A.KIND, name, cues, gt + rng.normal(0, 1, (h, w)).astype(np.float32), gt, {},
                       gt + rng.normal(0, 2, (h, w)).astype(np.float32))


def test_fit_head_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    from stereo_unc.models.cues import CueHead

    rng = np.random.default_rng(0)
    fit, sel = [_scene(rng, f"f{i}") for i in range(2)], [_scene(rng, "s")]
    init = CueHead(6, 2, 4, blend=True).state_dict()
    cfg = A.AdaptConfig(max_steps=3, batch=1, crop_h=16, crop_w=16, select_every_steps=1)
    ck = tmp_path / "fit.pt"
    _, info = A.fit_head(fit, sel, init, 2, 4, 2.0, cfg, ck, "plan", 60.0)
    assert info["steps"] == 3 and ck.is_file()
    cfg6 = A.AdaptConfig(max_steps=6, batch=1, crop_h=16, crop_w=16, select_every_steps=1)
    logs: list[str] = []
    _, info = A.fit_head(fit, sel, init, 2, 4, 2.0, cfg6, ck, "plan", 60.0, log=logs.append)
    assert info["steps"] == 6 and any("resumed the fit at step 3" in m for m in logs)
    assert [h["step"] for h in info["history"]] == list(range(7))
    _, info = A.fit_head(fit, sel, init, 2, 4, 2.0, cfg, ck, "another plan", 60.0)
    assert info["steps"] == 3  # a checkpoint of another plan is not resumed


def test_hold_blend_keeps_the_blend_and_refits_the_uncertainty(tmp_path: Path) -> None:
    """With hold_blend the head's blend logit stays near the starting head's while its MoG-EL outputs move; without
    it the blend moves too (the GT here says the blend is wrong: gamma is exact, the starting blend is not)."""
    import torch

    from stereo_unc.models.cues import CueHead

    rng = np.random.default_rng(1)
    fit = [_scene(rng, f"f{i}") for i in range(2)]
    fit = [replace(s, gamma=s.gt.copy()) for s in fit]  # gamma exact: the GT pulls the blend towards it
    torch.manual_seed(0)
    init = CueHead(6, 2, 4, blend=True).state_dict()
    ref = CueHead(6, 2, 4, blend=True)
    ref.load_state_dict(init)
    c = torch.from_numpy(fit[0].cues.astype(np.float32))[None]
    ys, xs = (torch.from_numpy(v.ravel()) for v in np.mgrid[0:24, 0:40])

    def moved(hold: float) -> tuple[float, float]:
        cfg = A.AdaptConfig(max_steps=40, batch=2, crop_h=16, crop_w=16, lr=1e-2, hold_blend=hold)
        head, _ = A.fit_head(fit, [], init, 2, 4, 2.0, cfg, tmp_path / f"h{hold}.pt", "p", 60.0)
        with torch.no_grad():
            a, b = head.at_points(c, ys, xs), ref.at_points(c, ys, xs)
        return float((a[8] - b[8]).abs().mean()), float((a[:8] - b[:8]).abs().mean())

    free_blend, free_unc = moved(0.0)
    held_blend, held_unc = moved(100.0)
    assert held_blend < 0.25 * free_blend
    assert free_unc > 0 and held_unc > 1.0  # the MoG-EL outputs are refitted either way


@pytest.fixture(scope="module")
def pairs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from stereo_unc.data.synthetic import SynthConfig, render_pair
    from stereo_unc.io.images import write_png
    from stereo_unc.io.pfm import write_pfm

    d = tmp_path_factory.mktemp("adapt_pairs")
    cfg = SynthConfig(height=64, width=112, max_disp=16.0)
    for sub in ("left", "right", "gt"):
        (d / sub).mkdir()
    for i in range(4):
        s = render_pair(i, cfg)
        write_png(d / "left" / f"p{i}.png", s["left"])
        write_png(d / "right" / f"p{i}.png", s["right"])
        write_pfm(d / "gt" / f"p{i}.pfm", s["disp"].astype(np.float32))
    return d


def _args(pairs: Path, out: Path, *extra: str) -> list[str]:
    return ["adapt", "--dataset", "generic", "--root", str(pairs), "--left", "left/*.png", "--right",
            "right/*.png", "--gt", "gt/*.pfm", "-o", str(out), "--minutes", "0.02", *extra]


@pytest.fixture(scope="module")
def adapted(pairs: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """A first run judged worse (not written, state kept), then the CLI run on the same -o, which resumes it."""
    from stereo_unc.evaluation.dataset_spec import DatasetSpec, open_samples

    torch.set_num_threads(1)
    work = tmp_path_factory.mktemp("adapt_out")
    out = work / "cam.pt"
    samples = open_samples(DatasetSpec("generic", pairs, left="left/*.png", right="right/*.png", gt="gt/*.pfm"))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(A, "MIN_FIT_SECONDS", 2.0)  # a test-sized fit and calibration: the paths are tested, not the fit
        mp.setattr(A, "calibrate", functools.partial(A.calibrate, pixels=400))
        mp.setattr(A, "verdict", lambda b, a: (False, "the adapted model is WORSE than the base: test"))
        first = A.adapt(samples, out, A.AdaptConfig(minutes=0.02), "generic")
    state = sorted(p.name for p in A.state_dir(out).iterdir())
    logs = work / "log.json"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(A, "MIN_FIT_SECONDS", 2.0)
        mp.setattr(A, "calibrate", functools.partial(A.calibrate, pixels=400))
        rc = _main(_args(pairs, out, "--json", str(logs)))
    return {"out": out, "first": first, "state": state, "rc": rc, "json": json.loads(logs.read_text())}


def test_worse_model_is_not_written_and_its_state_is_kept(adapted: dict) -> None:
    first = adapted["first"]
    assert not first.written and first.report["held_out"] == ["p3"]
    assert {"cache", "fit.pt", "candidate.pt", "plan.json"} <= set(adapted["state"])


def test_cli_writes_weights_and_record_with_the_report(adapted: dict) -> None:
    out: Path = adapted["out"]
    assert adapted["rc"] == 0 and out.is_file() and out.with_suffix(".toml").is_file()
    rep = adapted["json"]
    assert rep["written"] and rep["held_out"] == ["p3"] and rep["split"]["select"] == []
    for side in ("base", "adapted"):
        assert set(A.ROW_KEYS) <= set(rep[side]["summary"])
        assert np.isfinite(rep[side]["summary"]["EPE"])
    assert rep["fit"]["steps"] == adapted["first"].report["fit"]["steps"]  # resumed, budget already spent
    assert not A.state_dir(out).exists()  # removed after a write (no --keep-state)


def test_written_record_loads_through_predict_and_weights_show(adapted: dict, pairs: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    out: Path = adapted["out"]
    assert _main(["weights", "show", str(out), "--json", "-"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["name"] == "cam" and shown["installed"] and shown["report"]["better"]
    pred = tmp_path / "pred"
    rc = _main(["predict", str(pairs / "left" / "p0.png"), str(pairs / "right" / "p0.png"), "--weights", str(out),
                "-o", str(pred)])
    assert rc == 0 and any(pred.iterdir())


def test_the_adapted_record_keeps_the_base_novelty_reference_with_its_members(adapted: dict, pairs: Path) -> None:
    """Only the cue head was refit (no selection pairs): the base's members and so its [novelty] table stay, and a
    prediction through the path reports the novelty of its pair."""
    import tomllib

    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.io.images import read_pair
    from stereo_unc.weights import get_record, load_weights

    out: Path = adapted["out"]
    assert load_weights(str(out)).model.cfg.members == 2
    rec = tomllib.loads(out.with_suffix(".toml").read_text())
    assert rec["novelty"] == get_record("default").data["novelty"]
    left, right = read_pair(pairs / "left" / "p0.png", pairs / "right" / "p0.png")
    nov = Predictor(str(out), threads=1).predict(left, right, max_disp=16).meta["novelty"]
    assert set(nov) == {"novelty", "distance", "outside", "statistics"}


def test_existing_output_is_refused_and_kept(adapted: dict, pairs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out: Path = adapted["out"]
    before = out.read_bytes()
    assert _main(_args(pairs, out)) == 6
    assert "exists" in capsys.readouterr().err and out.read_bytes() == before


def test_changed_weights_file_is_refused_by_its_record(adapted: dict, tmp_path: Path) -> None:
    import shutil

    from stereo_unc.errors import WeightsError
    from stereo_unc.weights import load_weights

    p = tmp_path / "cam.pt"
    shutil.copy(adapted["out"], p)
    shutil.copy(Path(adapted["out"]).with_suffix(".toml"), p.with_suffix(".toml"))
    p.write_bytes(p.read_bytes() + b"\0")
    with pytest.raises(WeightsError, match="sha256 of its record"):
        load_weights(str(p))


def test_bad_layout_and_too_few_pairs_are_one_line_errors(pairs: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    assert _main(["adapt", "--dataset", "kitti2015", "--root", str(tmp_path), "-o", str(tmp_path / "x.pt")]) == 9
    assert capsys.readouterr().err.count("\n") == 1
    rc = _main(["adapt", "--dataset", "generic", "--root", str(pairs), "--left", "left/p[01].png", "--right",
                "right/p[01].png", "--gt", "gt/p[01].pfm", "-o", str(tmp_path / "x.pt")])
    err = capsys.readouterr().err
    assert rc == 9 and "at least 3 pairs" in err and err.count("\n") == 1


def test_cost_at_interpolates_the_census_window_and_stops_at_its_ends() -> None:
    from stereo_unc.training.adapt_selfsup import cost_at

    costs = torch.tensor([[0.9], [0.5], [0.1], [0.3], [0.7]])  # offsets -2..2 around gamma
    at = [float(cost_at(costs, torch.tensor([d]), 2)) for d in (-2.0, -0.5, 0.0, 0.25, 2.0, 5.0, -7.0)]
    assert at == pytest.approx([0.9, 0.3, 0.1, 0.15, 0.7, 0.7, 0.9])
    d = torch.tensor([0.6], requires_grad=True)
    cost_at(costs, d, 2).sum().backward()
    assert float(d.grad) == pytest.approx(0.2)  # the slope between offsets 0 and 1


def test_self_supervised_loss_moves_the_blend_towards_the_better_match() -> None:
    """Where the census cost is low at SGBM's kept match and high at gamma, the photometric loss pushes the blend
    weight towards the kept match (and the reverse), starting from a head that blends half way."""
    from stereo_unc.classical.cues import N_BASE_CUES
    from stereo_unc.models.cues import CueHead
    from stereo_unc.training.adapt_selfsup import self_loss
    from stereo_unc.training.cue_fit import CachedScene

    h, w, r, k = 16, 24, 2, 2
    rng = np.random.default_rng(0)
    cues = rng.normal(0, 0.1, (N_BASE_CUES + 2 * r + 2, h, w)).astype(np.float16)
    cues[4] = 0.0  # no SGBM validity: the blend's other end is the devkit fill of d0 (here gamma - 1 everywhere)
    gamma = np.full((h, w), 8.0, np.float32)
    d0 = np.full((h, w), 7.0, np.float32)
    for j, o in enumerate(range(-r, r + 1)):  # cost lowest at gamma - 1 on the left half, at gamma on the right
        cues[N_BASE_CUES + j, :, : w // 2] = abs(o + 1) / 2
        cues[N_BASE_CUES + j, :, w // 2 :] = abs(o) / 2
    s = CachedScene(A.KIND, "s", cues, gamma, np.full((h, w), np.inf, np.float32), {}, d0)
    s.alt = d0  # the blend's other end, as cue_fit.alt_of would derive it
    torch.manual_seed(0)
    head = CueHead(cues.shape[0], k, 4, blend=True)
    teacher = CueHead(cues.shape[0], k, 4, blend=True)
    teacher.load_state_dict(head.state_dict())
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    for _ in range(60):
        opt.zero_grad()
        self_loss(head, teacher, s, rng, (h, w), h * w, k, r, 0.0, 0.0).backward()
        opt.step()
    with torch.no_grad():
        logit = torch.nn.functional.interpolate(head.half(torch.from_numpy(cues.astype(np.float32))[None]),
                                                size=(h, w), mode="bilinear")[0, 4 * k]
    left, right = float(logit[:, 2 : w // 2 - 2].mean()), float(logit[:, w // 2 + 2 : -2].mean())
    assert left < 0 < right  # sigmoid(logit) is the weight of gamma


def test_mixed_gt_is_refused_and_no_gt_is_chosen_when_none_has_it() -> None:
    class S:
        def __init__(self, name: str, gt: bool) -> None:
            self.name, self.parts = name, {"gt"} if gt else set()

        def has(self, part: str) -> bool:
            return part in self.parts

    assert A.uses_gt([S("a", True), S("b", True)]) and not A.uses_gt([S("a", False), S("b", False)])
    assert not A.uses_gt([S("a", True), S("b", True)], "off")
    with pytest.raises(DatasetError, match="1 of 2 pair"):
        A.uses_gt([S("a", True), S("b", False)])
    with pytest.raises(DatasetError, match="no GT"):
        A.uses_gt([S("a", False)], "on")
    with pytest.raises(OptionError):
        A.uses_gt([S("a", True)], "sometimes")


def test_adapt_without_gt_keeps_the_calibration_and_reports_without_gt(pairs: Path, tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """``--no-gt`` on pairs that have GT: nothing reads it (the cache holds no GT), the base calibration is kept,
    the report has the no-GT scores, and a written record says how it was adapted."""
    from stereo_unc.weights import load_weights

    out = tmp_path / "nogt.pt"
    logs = tmp_path / "r.json"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(A, "MIN_FIT_SECONDS", 2.0)
        mp.setattr("stereo_unc.data.datasets.Sample.gt", property(lambda self: pytest.fail("GT was read")))
        rc = _main(_args(pairs, out, "--no-gt", "--keep-state", "--json", str(logs)))
    rep = json.loads(logs.read_text())
    assert rep["mode"] == "self-supervised" and rc in (0, 10)
    for side in ("base", "adapted"):
        s = rep[side]["summary"]
        assert set(s) == {"recon_l1", "census", "lr_consistent", "inside"}
        assert 0 <= s["lr_consistent"] <= 100 and s["recon_l1"] >= 0 and 0 < s["census"] < 1
    base = load_weights("default").model.cfg
    assert rep["calibration"]["scale"] == base.calibration_scale and rep["calibration"]["fitted"] is False
    assert "no GT" in capsys.readouterr().out
    if rc == 0:
        rec = (tmp_path / "nogt.toml").read_text()
        assert 'mode = "self-supervised"' in rec and "without GT" in rec


def test_self_verdict_needs_a_measurable_gain() -> None:
    from stereo_unc.training.adapt_selfsup import self_verdict

    base = {"summary": {"census": 0.2, "recon_l1": 7.0, "lr_consistent": 80.0}}
    ok, text = self_verdict(base, {"summary": {"census": 0.19999, "recon_l1": 7.0, "lr_consistent": 80.0}})
    assert not ok and "no measurable change" in text
    ok, text = self_verdict(base, {"summary": {"census": 0.19, "recon_l1": 6.9, "lr_consistent": 81.0}})
    assert ok and "better" in text
    ok, text = self_verdict(base, {"summary": {"census": 0.21, "recon_l1": 7.2, "lr_consistent": 79.0}})
    assert not ok and "WORSE" in text


def test_adapted_weights_run_the_lite_runtime_as_torch_does(adapted: dict, pairs: Path) -> None:
    """The adapted weights ship lite graphs beside them (exported from the adapted model, weights read from its .pt):
    ``--runtime auto`` takes lite, and lite gives torch's answer."""
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.io.images import read_pair
    from stereo_unc.lite.graphs import graph_names
    from stereo_unc.lite.select import choose_runtime, open_predictor
    from stereo_unc.weights import load_weights

    out = str(adapted["out"])
    names = graph_names(load_weights(out).model.cfg.to_dict())  # with the base's refinement ensemble, if kept
    assert sorted(p.name for p in Path(out).parent.glob("cam.*.onnx")) == sorted(f"cam.{g}.onnx" for g in names)
    assert choose_runtime("auto", out) == "lite"
    left, right = read_pair(pairs / "left" / "p0.png", pairs / "right" / "p0.png")
    lite = open_predictor(out, "auto", threads=1)
    assert lite.describe()["runtime"] == "lite"
    a, b = lite.predict(left, right, max_disp=16), Predictor(out, threads=1).predict(left, right, max_disp=16)
    assert float(np.abs(a.disparity - b.disparity).max()) < 1e-3
    rel = np.abs(a.epistemic - b.epistemic) / np.maximum(np.abs(b.epistemic), 1e-12)
    assert float(np.quantile(rel, 0.999)) < 1e-3


def test_leftover_lite_graphs_of_the_output_are_not_overwritten(tmp_path: Path) -> None:
    from stereo_unc.errors import OutputExistsError

    (tmp_path / "cam.unc.onnx").write_bytes(b"not ours")
    with pytest.raises(OutputExistsError, match="cam.unc.onnx exists"):
        A.adapt([], tmp_path / "cam.pt")
    assert (tmp_path / "cam.unc.onnx").read_bytes() == b"not ours"
