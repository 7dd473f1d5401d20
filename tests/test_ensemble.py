"""The refinement ensemble (HybridConfig.members): its variance, the aleatoric / epistemic split it gives
(stereo_unc.mogel_maps.ensemble_split), the forward that runs it, and the fit that makes the members
(stereo_unc.training.ensemble)."""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from stereo_unc.cue_hybrid import ensemble_variance, member_names
from stereo_unc.mogel_maps import ensemble_split


def test_ensemble_variance_is_the_spread_of_the_members() -> None:
    a = np.zeros((2, 3), np.float32)
    b = np.full((2, 3), 2.0, np.float32)
    assert np.allclose(ensemble_variance([a, b]), 1.0)
    assert np.allclose(ensemble_variance([a, a, a]), 0.0)
    assert member_names(3) == ("member0", "member1", "member2")


def test_the_split_keeps_the_total_and_bounds_the_epistemic_by_it() -> None:
    rng = np.random.default_rng(0)
    ale = rng.uniform(0.1, 2.0, (4, 5)).astype(np.float32)
    epi = rng.uniform(0.1, 2.0, (4, 5)).astype(np.float32)
    var = rng.uniform(0.0, 6.0, (4, 5)).astype(np.float32)
    out = ensemble_split(ale, epi, var)
    total = ale.astype(np.float64) + epi
    assert np.allclose(out["aleatoric"] + out["epistemic"], total, rtol=1e-6)
    assert np.allclose(out["epistemic"], np.minimum(var, total), rtol=1e-6)
    assert (out["aleatoric"] >= 0).all()
    assert out["mogel_aleatoric"] is ale and out["mogel_epistemic"] is epi
    inf = ensemble_split(np.array([[np.inf]], np.float32), np.array([[1.0]], np.float32),
                         np.array([[3.0]], np.float32))
    assert np.isposinf(inf["aleatoric"][0, 0]) and inf["epistemic"][0, 0] == 3.0


@pytest.fixture(scope="module")
def member_models() -> tuple[object, object]:
    """The default model without its members, and a copy with two members: an exact copy of its refinement and a
    perturbed one."""
    from stereo_unc.models.hybrid import HybridStereo
    from stereo_unc.weights import load_weights

    torch.set_num_threads(1)
    shipped = load_weights("default").model
    base = HybridStereo(replace(shipped.cfg, members=0)).eval()
    base.load_state_dict({n: v for n, v in shipped.state_dict().items() if not n.startswith("members.")})
    m = HybridStereo(replace(base.cfg, members=2)).eval()
    own = m.state_dict()
    state = {n: v for n, v in base.state_dict().items()}
    for i in range(2):
        for n, v in base.refine.state_dict().items():
            v = v.clone()
            if i == 1 and v.ndim == 4:
                v = v + 0.02 * torch.randn(v.shape, generator=torch.Generator().manual_seed(hash(n) % 2**31))
            state[f"members.{i}.{n}"] = v
    assert set(state) == set(own)
    m.load_state_dict(state, strict=True)
    return base, m


def _predict(model: object, left: np.ndarray, right: np.ndarray) -> object:
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.weights import LoadedWeights, load_weights

    lw = load_weights("default")
    return Predictor(loaded=LoadedWeights(model, lw.name, lw.sha256, lw.name)).predict(left, right, max_disp=32)


def test_members_change_the_split_not_the_disparity_nor_the_total(member_models: tuple) -> None:
    """Against the same model without members: the same disparity and total; the shipped default's members too."""
    from stereo_unc.data.synthetic import SynthConfig, render_pair
    from stereo_unc.weights import load_weights

    base, m = member_models
    shipped = load_weights("default").model
    assert shipped.cfg.members == 2
    s = render_pair(3, SynthConfig(height=64, width=120, max_disp=20.0))
    p0 = _predict(base, s["left"], s["right"])
    assert p0.mogel_aleatoric is None and "mogel_aleatoric" not in p0.meta["outputs"]
    for model in (m, shipped):
        p1 = _predict(model, s["left"], s["right"])
        assert np.array_equal(p0.disparity, p1.disparity)
        assert "mogel_aleatoric" in p1.meta["outputs"]
        assert np.allclose(p1.total, p0.total, rtol=1e-5, atol=1e-6)
        assert np.allclose(p1.mogel_aleatoric + p1.mogel_epistemic, p0.total, rtol=1e-5)
        assert np.allclose(p1.mogel_epistemic, p0.epistemic, rtol=1e-5)
        assert p1.epistemic.max() > 0 and (p1.epistemic <= p1.total * (1 + 1e-6)).all()


def test_a_member_equal_to_the_refinement_adds_no_variance(member_models: tuple) -> None:
    """With only the exact copy as member, the ensemble's variance is 0: everything is aleatoric."""
    from stereo_unc.cue_hybrid import forward
    from stereo_unc.data.synthetic import SynthConfig, render_pair
    from stereo_unc.models.hybrid import classical_prior
    from stereo_unc.models.stacks import TorchStacks

    _, m = member_models
    one = copy.deepcopy(m)
    one.members = one.members[:1]
    cfg = replace(one.cfg, members=1)
    s = render_pair(4, SynthConfig(height=64, width=120, max_disp=20.0))
    lf, rf = (s[k].astype(np.float32).transpose(2, 0, 1) / 255.0 for k in ("left", "right"))
    pr = classical_prior(cfg, s["left"], s["right"], 32)
    d_right = np.full(pr.disparity.shape, np.nan, np.float32)
    out = forward(cfg, TorchStacks(one), lf, rf, pr.disparity.astype(np.float32),
                  pr.valid.astype(np.float32), d_right)
    assert np.array_equal(out["ens_var"], np.zeros_like(out["disp"]))


def _cached(base: object, seed: int, noisy: bool) -> list:
    """Two small synthetic pairs (render seeds ``seed``, ``seed + 1``) cached with their refinement inputs through
    ``base``; with ``noisy`` each one's ``noise:3`` copy too (named ``pI@noise-3``)."""
    from stereo_unc.classical.corrupt import parse_corruptions
    from stereo_unc.data.synthetic import SynthConfig, render_pair
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training import adapt as A
    from stereo_unc.training.cue_fit import cache_scene
    from stereo_unc.weights import LoadedWeights, load_weights

    lw = load_weights("default")
    pr = Predictor(loaded=LoadedWeights(A.unblended(base), "t", lw.sha256, "t"))
    scenes = []
    for i in range(2):
        s = render_pair(seed + i, SynthConfig(height=64, width=120, max_disp=20.0))
        scenes.append(cache_scene(pr, s["left"], s["right"], s["disp"], 32, "kitti", f"p{i}", refine_inputs=True))
        if noisy:
            left, right = parse_corruptions("noise:3")[0].apply(s["left"], s["right"], f"p{i}")
            scenes.append(cache_scene(pr, left, right, s["disp"], 32, "kitti", f"p{i}@noise-3", refine_inputs=True))
    return scenes


def _fit_twice(base: object, scenes: list, cfg: object, tmp_path: Path) -> dict:
    """A member fitted twice from the same seed: it moved from the refinement, and the two fits are equal."""
    from stereo_unc.training import ensemble as E

    sd = E.fit_member(base, scenes, 1, cfg, tmp_path / "a.ckpt")
    again = E.fit_member(base, scenes, 1, cfg, tmp_path / "b.ckpt")
    ref = base.refine.state_dict()
    assert any(not torch.equal(v, ref[n]) for n, v in sd.items())  # it moved
    assert all(torch.equal(v, again[n]) for n, v in sd.items())  # seeded
    return sd


def test_fit_member_moves_the_refinement_and_writes_weights_that_load(tmp_path: Path,
                                                                      member_models: tuple) -> None:
    from stereo_unc.training import ensemble as E
    from stereo_unc.weights import load_weights

    base, _ = member_models
    sd = _fit_twice(base, _cached(base, 20, noisy=False), E.MemberConfig(steps=3, lr=1e-3, batch=1, crop_h=48,
                                                                          crop_w=96), tmp_path)
    out = tmp_path / "ens.pt"
    E.write_ensemble("default", [sd, sd], out, {"members": 2})
    loaded = load_weights(str(out))
    assert loaded.model.cfg.members == 2 and len(loaded.model.members) == 2
    assert torch.equal(loaded.model.members[1].full[0].weight, sd["full.0.weight"])


def test_consistency_pairs_crops_and_penalises_a_noise_dependent_deviation(tmp_path: Path,
                                                                         member_models: tuple) -> None:
    """With ``consistency`` the crops come in pairs (a scene and its noisy copy, at the same place); the term is 0
    for a member equal to the refinement, and positive for one whose deviation from it changes with the noise;
    the seeded fit moves the member and repeats."""
    from stereo_unc.training import ensemble as E

    base, m = member_models
    scenes = _cached(base, 30, noisy=True)
    groups = E.scene_copies(scenes)
    assert sorted(groups) == ["p0", "p1"] and sorted(groups["p0"]) == ["clean", "noise:3"]
    cfg = E.MemberConfig(steps=3, lr=1e-3, batch=2, crop_h=48, crop_w=96, consistency=1.0)
    rng = np.random.default_rng(0)
    xc, dc, xn, dn, gt = E.paired_batch(groups, ["p0", "p1"], rng, cfg)
    assert xc.shape == xn.shape == (2, scenes[0].refine_in.shape[0], 48, 96) and gt.shape == dc.shape == (2, 1, 48, 96)
    assert not torch.equal(xc, xn) and not torch.equal(xc[:, :3], xn[:, :3])  # the copy's image differs
    batch = (xc, dc, xn, dn, gt)
    from stereo_unc.training.adapt_refine import crop_loss

    fit = 0.5 * (crop_loss(base, xc, dc, gt) + crop_loss(base, xn, dn, gt))
    with torch.no_grad():
        assert float(E.consistency_loss(base, base, batch, 1.0)) == pytest.approx(float(fit), rel=1e-6)
        perturbed = copy.deepcopy(base)
        perturbed.refine.load_state_dict(m.members[1].state_dict())  # the perturbed member of member_models
        more = float(E.consistency_loss(perturbed, base, batch, 1.0)) - float(
            0.5 * (crop_loss(perturbed, xc, dc, gt) + crop_loss(perturbed, xn, dn, gt)))
        assert more > 0
    _fit_twice(base, scenes, cfg, tmp_path)
    with pytest.raises(ValueError, match="clean copy"):
        E.paired_batch(E.scene_copies(scenes[:1]), ["p0"], rng, cfg)
