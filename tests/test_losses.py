import pytest
import torch

from stereo_unc.training.config import load_config
from stereo_unc.training.losses import compute_losses, robust_error


def test_robust_error_value_and_mask():
    gt = torch.tensor([[0.0, 10.0, float("inf"), 5.0]])
    pred = torch.tensor([[1.5, 10.0, 3.0, 20.0]])
    valid = torch.isfinite(gt)
    # e = 1.5, 0, (masked), 15 with c = 1.5: 0.5, 0, 225/227.25
    want = (0.5 + 0.0 + 225 / 227.25) / 3
    assert robust_error(pred, gt, valid, 1.5).item() == pytest.approx(want, rel=1e-6)


def test_robust_error_gradient_redescends():
    gt = torch.zeros(4)
    pred = torch.tensor([0.5, 1.5 / 3 ** 0.5, 3.0, 30.0], requires_grad=True)
    robust_error(pred, gt, torch.ones(4, dtype=torch.bool), 1.5).backward()
    g = pred.grad.abs()
    assert g[1] > g[0] and g[1] > g[2] > g[3]  # peak at c / sqrt(3), then falls off
    assert g[3] < 0.01 * g[1]  # a gross outlier barely pulls the estimate


def test_compute_losses_adds_robust_only_when_weighted():
    gt = torch.full((1, 4, 5), 2.0)
    out = {"disp": torch.full((1, 4, 5), 3.0)}
    batch = {"disp": gt}
    base = load_config("hybrid-sgbm")["loss"]
    off = compute_losses(out, batch, base, None, 0)
    assert "robust" not in off
    on = compute_losses(out, batch, dict(base, w_robust=2.0), None, 0)
    r = 1 / (1 + 1.5 ** 2)
    assert on["robust"].item() == pytest.approx(r, rel=1e-6)
    assert on["total"].item() == pytest.approx(off["total"].item() + 2.0 * r, rel=1e-6)


def test_out_of_view_weight_marks_matches_left_of_the_right_view():
    from stereo_unc.training.losses import out_of_view_weight

    gt = torch.tensor([[[3.0, 3.0, 1.0, float("inf"), 2.0]]])  # x = 0..4
    valid = torch.isfinite(gt)
    w = out_of_view_weight(gt, valid, 4.0)
    # x - d: -3, -2, 1, (unknown), 2
    assert w.tolist() == [[[5.0, 5.0, 1.0, 0.0, 1.0]]]


def test_out_of_view_weight_changes_the_l1_term():
    gt = torch.tensor([[[3.0, 1.0, 1.0, 1.0]]])  # only x = 0 is out of view
    out = {"disp": torch.tensor([[[7.0, 1.0, 1.0, 1.0]]])}  # error 4 there, 0 elsewhere
    base = load_config("hybrid-sgbm")["loss"]
    plain = compute_losses(out, {"disp": gt}, base, None, 0)["l1"].item()
    heavy = compute_losses(out, {"disp": gt}, dict(base, w_out_of_view=4.0), None, 0)["l1"].item()
    assert plain == pytest.approx(3.5 / 4) and heavy == pytest.approx(5 * 3.5 / 8)
