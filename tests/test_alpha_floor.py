"""alpha_min: the floor on the evidential alpha (stereo_unc.mogel.alpha_floor_raw), the hybrid model option that
applies it, and its recipe (the row-wise init.reset it uses is tested in test_head_full.py)."""

from pathlib import Path

import pytest
import tomllib
import torch
import torch.nn.functional as F

from stereo_unc import mogel
from stereo_unc.errors import OptionError
from stereo_unc.models.hybrid import HybridConfig, HybridStereo

CFG = {"K": 3, "width": 8, "levels": 3, "sgbm_pad": True, "pad_untrusted": True, "fill_features": True,
       "border_features": True}


@pytest.mark.parametrize("alpha_min", [1.25, 2.0, 5.0])
def test_activated_alpha_is_floor_plus_softplus(alpha_min):
    raw = torch.linspace(-40.0, 40.0, 81)
    got = mogel.from_parts(torch.zeros(81), torch.zeros(81, 1), torch.zeros(81, 1),
                           mogel.alpha_floor_raw(raw, alpha_min)[:, None], torch.zeros(81, 1)).alpha[:, 0]
    want = alpha_min + F.softplus(raw) + mogel.EPS
    assert torch.allclose(got, want, rtol=1e-6, atol=1e-6)
    assert float(got.min()) >= alpha_min - 1e-6


def test_floor_keeps_gradients_and_variances_finite():
    raw = torch.full((5,), -30.0, requires_grad=True)  # softplus underflows: the paper's alpha would be 1 + EPS
    a = 1.0 + F.softplus(mogel.alpha_floor_raw(raw, 2.0)) + mogel.EPS
    (1.0 / (a - 1.0)).sum().backward()
    assert torch.isfinite(raw.grad).all()
    assert float((1.0 / (a.detach() - 1.0)).max()) <= 1.0 + 1e-5  # alpha - 1 >= 1: variance <= 2 x scale^2


def test_floor_one_is_identity_and_bad_floors_rejected():
    raw = torch.randn(7)
    assert mogel.alpha_floor_raw(raw, 1.0) is raw
    for bad in (0.5, float("nan"), float("inf")):
        with pytest.raises(OptionError):
            mogel.alpha_floor_raw(raw, bad)


def _inputs() -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(3)
    left, right = torch.rand(1, 3, 32, 48, generator=g), torch.rand(1, 3, 32, 48, generator=g)
    return left, right, torch.rand(1, 1, 32, 48, generator=g) * 8, torch.ones(1, 1, 32, 48)


def test_hybrid_alpha_min_changes_alpha_only():
    torch.manual_seed(0)
    base = HybridStereo(HybridConfig(**CFG)).eval()
    floored = HybridStereo(HybridConfig(**CFG, alpha_min=2.0)).eval()
    floored.load_state_dict(base.state_dict())
    with torch.no_grad():
        a, b = base(*_inputs()), floored(*_inputs())
    pa, pb = mogel.activate(a["mog_raw"], 3), mogel.activate(b["mog_raw"], 3)
    assert torch.equal(a["disp"], b["disp"])
    for name in ("p", "nu", "beta"):
        assert torch.equal(getattr(pa, name), getattr(pb, name))
    assert torch.allclose(pb.alpha, pa.alpha + 1.0, atol=1e-5)


def test_alpha_recipe_resets_the_alpha_rows_of_its_k():
    """The recipe's reset rows are exactly 2K:3K of the head's last layer, the alpha outputs."""
    path = Path(__file__).parents[1] / "stereo_unc" / "configs" / "hybrid-sgbm-alpha.toml"
    cfg = tomllib.loads(path.read_text())
    k = cfg["model"]["config"]["K"]
    assert sorted(cfg["init"]["reset"]) == sorted([f"refine.mog_head.1.weight[{2 * k}:{3 * k}]",
                                                   f"refine.mog_head.1.bias[{2 * k}:{3 * k}]"])
    assert cfg["model"]["config"]["alpha_min"] > 1.0
