"""The real-dev training source (data.source = "realdev"): train split only, seeded corruptions, the loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stereo_unc.training import realdev
from stereo_unc.training.config import load_config
from stereo_unc.training.data import RealDevCrops
from tests.conftest import shared_path

SMALL = ["data.height=64", "data.width=96", "data.workers=0", "data.val_size=0"]


def _cfg(root, extra=()):
    return load_config("hybrid-sgbm-realdev", SMALL + [f"data.root={root}", *extra])


def test_realdev_crops_read_only_training_scenes_and_alternate_kinds(monkeypatch):
    root = shared_path("data", "real-dev")
    seen: list[tuple[str, str]] = []
    orig = realdev.Scene.load

    def spy(self):
        seen.append((self.kind, self.name))
        return orig(self)

    monkeypatch.setattr(realdev.Scene, "load", spy)
    ds = RealDevCrops(_cfg(root), seed=3, with_sgbm=False)
    items = [ds[i] for i in range(24)]
    val = {(s.kind, s.name) for s in realdev.split(root)["val"]}
    assert seen and not set(seen) & val
    assert {k for k, _ in seen} == {"kitti", "middlebury"}
    for it in items:
        assert it["left"].shape == (3, 64, 96) and it["disp"].shape == (64, 96)
        assert torch.isfinite(it["disp"]).any()  # crops with GT are preferred


def test_realdev_crops_are_seeded_and_corrupted_on_request():
    root = shared_path("data", "real-dev")
    clean = RealDevCrops(_cfg(root, ["data.p_clean=1.0"]), seed=3, with_sgbm=False)
    noisy = RealDevCrops(_cfg(root, ["data.p_clean=0.0", 'data.corrupt=["noise:5"]']), seed=3, with_sgbm=False)
    again = RealDevCrops(_cfg(root, ["data.p_clean=0.0", 'data.corrupt=["noise:5"]']), seed=3, with_sgbm=False)
    a, b, c = clean[4], noisy[4], again[4]
    assert torch.equal(a["disp"], b["disp"])  # same scene and crop; GT untouched
    assert torch.equal(b["left"], c["left"])  # reproducible per item
    assert (a["left"] - b["left"]).abs().mean() > 0.02  # noise:5 changed the views
    assert not torch.equal(noisy[6]["left"], noisy[4]["left"])


def test_realdev_training_runs_a_step_with_the_sgbm_prior(tmp_path):
    root = shared_path("data", "real-dev")
    from stereo_unc.training.loop import train

    cfg = _cfg(root, ["optim.batch=1", "run.max_steps=1", "run.threads=1", "model.config.K=3",
                      "model.config.width=8", "model.config.levels=3", "init.freeze=[]"])
    train(cfg, tmp_path / "r", log=lambda m: None)
    state = torch.load(tmp_path / "r" / "last.pt", weights_only=True)
    assert int(state["step"]) == 1
    assert all(np.isfinite(v.numpy()).all() for v in state["state_dict"].values() if v.is_floating_point())


def test_unknown_realdev_root_is_a_clear_error(tmp_path):
    from stereo_unc.errors import DatasetError

    with pytest.raises(DatasetError, match="real-dev root"):
        RealDevCrops(_cfg(tmp_path), seed=0, with_sgbm=False)


def test_real_crops_of_a_dataset_carry_the_sgbm_prior():
    from stereo_unc.training.data import RealCrops

    root = shared_path("data", "real", "kitti2015")
    cfg = load_config("hybrid-sgbm", SMALL + ["data.source=kitti2015", f"data.root={root}"])
    ds = RealCrops(cfg, seed=1, with_sgbm=True)
    a, b = ds[2], ds[2]
    assert a["left"].shape == (3, 64, 96) and a["prior_disp"].shape[-2:] == (64, 96)
    assert torch.equal(a["left"], b["left"]) and torch.equal(a["prior_disp"], b["prior_disp"])


def test_cross_fitting_folds_split_each_kind_and_the_held_out_fold_is_never_read(monkeypatch):
    root = shared_path("data", "real-dev")
    train = realdev.split(root)["train"]
    fold = realdev.fold_of(train, 2)
    assert set(fold) == {f"{s.kind}/{s.name}" for s in train}
    for kind in ("kitti", "middlebury"):
        n = [sum(1 for k, v in fold.items() if k.startswith(kind) and v == f) for f in (0, 1)]
        assert abs(n[0] - n[1]) <= 1 and min(n) > 0
    seen: list[str] = []
    orig = realdev.Scene.load

    def spy(self):
        seen.append(f"{self.kind}/{self.name}")
        return orig(self)

    monkeypatch.setattr(realdev.Scene, "load", spy)
    ds = RealDevCrops(_cfg(root, ["data.folds=2", "data.holdout_fold=1"]), seed=3, with_sgbm=False)
    for i in range(40):
        ds[i]
    assert seen and all(fold[k] == 0 for k in seen)
    with pytest.raises(ValueError, match="folds"):
        realdev.fold_of(train, 0)


def test_a_held_out_fold_outside_the_folds_is_a_clear_error():
    from stereo_unc.errors import OptionError

    root = shared_path("data", "real-dev")
    with pytest.raises(OptionError, match="holdout_fold"):
        RealDevCrops(_cfg(root, ["data.folds=2", "data.holdout_fold=2"]), seed=0, with_sgbm=False)


def test_rescale_shrinks_views_and_gt_and_keeps_unknown_gt():
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
    right = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
    gt = np.full((40, 60), 12.0, np.float32)
    gt[:, :30] = np.inf
    sl, sr, sg = realdev.rescale(left, right, gt, 0.5)
    assert sl.shape == sr.shape == (20, 30, 3) and sl.dtype == np.uint8 and sg.shape == (20, 30)
    assert np.all(np.isinf(sg[:, :15])) and np.allclose(sg[:, 15:], 6.0)
    assert abs(float(sl.mean()) - float(left.mean())) < 2.0  # an area filter, not a crop
    with pytest.raises(ValueError):
        realdev.rescale(left, right, gt, 1.5)


def test_copy_of_a_scene_rescales_or_corrupts_by_its_spec(monkeypatch):
    rng = np.random.default_rng(1)
    views = (rng.integers(0, 256, (32, 48, 3), dtype=np.uint8), rng.integers(0, 256, (32, 48, 3), dtype=np.uint8),
             np.full((32, 48), 8.0, np.float32))
    scene = realdev.Scene("kitti", "x", *(Path("/nonexistent"),) * 3, 256.0)
    monkeypatch.setattr(realdev.Scene, "load", lambda self: tuple(np.copy(v) for v in views))
    same = realdev.copy_of(scene, None)
    assert all(np.array_equal(a, b) for a, b in zip(same, views, strict=True))
    small = realdev.copy_of(scene, "scale:0.25")
    assert small[0].shape == (8, 12, 3) and np.allclose(small[2], 2.0)
    dark = realdev.copy_of(scene, "dark:3")
    assert dark[0].shape == views[0].shape and dark[0].mean() < views[0].mean() and np.array_equal(dark[2], views[2])
