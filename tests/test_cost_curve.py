"""stereo_unc.models.matching.cost_curve_features and the model option that feeds it to the uncertainty U-Net."""

import pytest
import torch
import torch.nn.functional as F

from stereo_unc.models.hybrid import HybridConfig, HybridStereo
from stereo_unc.models.matching import census_bits, cost_curve_features

H, W, D = 48, 128, 10


def _texture(seed: int, width: int = W + 60) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return F.interpolate(torch.rand(1, 1, H // 2, width // 2, generator=g), size=(H, width), mode="bilinear")


def _pair(base: torch.Tensor, d: int = D) -> tuple[torch.Tensor, torch.Tensor]:
    """left(x) = right(x - d)."""
    return base[..., 30 : 30 + W], base[..., 30 + d : 30 + d + W]


def _at(disp: float, h: int = H, w: int = W) -> torch.Tensor:
    return torch.full((1, 1, h, w), disp)


def _brute(left: torch.Tensor, right: torch.Tensor, g_full: float, max_disp: int, exclude: float = 2.0):
    """The definition, pixel by pixel on the half-resolution grid (constant disparity)."""
    bl = census_bits(F.avg_pool2d(left, 2), 2)[0]
    br = census_bits(F.avg_pool2d(right, 2), 2)[0]
    c, hh, hw = bl.shape
    levels = min(max_disp // 2 + 2, hw)
    g = min(max(g_full / 2.0, 0.0), levels - 1.0)
    out = torch.zeros(3, hh, hw)
    for y in range(hh):
        for x in range(hw):
            curve = [float((bl[:, y, x] * (1 - br[:, y, x - d]) + (1 - bl[:, y, x]) * br[:, y, x - d]).mean())
                     if x - d >= 0 else None for d in range(levels)]
            filled = [1.0 if v is None else v for v in curve]  # cost 1 where there is no match
            d0 = min(int(g), levels - 1)
            d1 = min(d0 + 1, levels - 1)
            cg = filled[d0] + (g - d0) * (filled[d1] - filled[d0])
            ins = [v for v in curve if v is not None]
            far = [v for d, v in enumerate(curve) if v is not None and abs(d - g) >= exclude]
            out[:, y, x] = torch.tensor([cg, min(far + [1.0]) - cg, sum(ins) / len(ins) - min(ins)])
    return out


def test_matches_the_definition():
    left, right = _pair(_texture(0), 6)
    left, right = left[..., :16, :40], right[..., :16, :40]
    for g in (6.0, 7.0, 30.0):
        f = cost_curve_features(left, right, _at(g, 16, 40), 24)
        ref = _brute(left, right, g, 24)
        assert torch.allclose(f[0, :, ::2, ::2], ref, atol=1e-5), g
        assert torch.equal(f[0, :, ::2, ::2], f[0, :, 1::2, 1::2])  # one value per 2x2 block


def test_margin_separates_right_wrong_and_ambiguous_answers():
    left, right = _pair(_texture(1))
    right_ans = cost_curve_features(left, right, _at(D), 64)[0, :, :, 40:]
    wrong_ans = cost_curve_features(left, right, _at(D + 20), 64)[0, :, :, 40:]
    assert right_ans[1].mean() > 0.1 and wrong_ans[1].mean() < -0.1  # margin of the answer
    assert right_ans[0].mean() < wrong_ans[0].mean() - 0.2  # cost at the answer
    x = torch.arange(W + 60, dtype=torch.float32)
    stripes = (0.5 + 0.5 * torch.sin(2 * torch.pi * x / 8)).view(1, 1, 1, -1).expand(1, 1, H, -1)
    amb = cost_curve_features(*_pair(stripes), _at(D), 64)[0, :, :, 40:]
    assert amb[1].abs().mean() < 0.02  # period 8 px: a competing match as good 8 px away
    flat = cost_curve_features(torch.full((1, 1, H, W), 0.4), torch.full((1, 1, H, W), 0.4), _at(D), 64)[0]
    assert flat[2].abs().max() < 1e-6 and right_ans[2].mean() > 0.2  # flat curve where there is no texture


def test_chunks_bands_and_odd_sizes():
    left, right = _pair(_texture(2))
    full = cost_curve_features(left, right, _at(D), 64)
    assert torch.equal(full, cost_curve_features(left, right, _at(D), 64, chunk_bytes=1))
    band = cost_curve_features(left[:, :, 16:], right[:, :, 16:], _at(D, H - 16), 64)  # starts on an even row
    assert torch.equal(full[:, :, 24:], band[:, :, 8:])  # away from the band's top edge (census window)
    odd = cost_curve_features(left[..., :47, :127], right[..., :47, :127], _at(D, 47, 127), 64)
    assert odd.shape == (1, 3, 47, 127) and torch.isfinite(odd).all()


def test_model_option_needs_the_branch_and_widens_it():
    with pytest.raises(ValueError, match="needs unc_branch"):
        HybridStereo(HybridConfig(K=3, width=8, levels=3, unc_curve=True))
    a = HybridStereo(HybridConfig(K=3, width=8, levels=3, unc_branch=True))
    b = HybridStereo(HybridConfig(K=3, width=8, levels=3, unc_branch=True, unc_curve=True))
    assert b.unc.in_channels == a.unc.in_channels + 3
