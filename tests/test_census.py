"""The census transform and local census cost: the numpy implementation (stereo_unc.classical.census, what both
runtimes run without gradients) against the differentiable torch form (stereo_unc.models.matching, what FGSM and
training differentiate)."""

from __future__ import annotations

import numpy as np
import torch

from stereo_unc.classical import census
from stereo_unc.models import matching


def _differentiable(fn, *args):
    """``fn`` on tensors that require a gradient: the torch form, not the numpy dispatch."""
    args = [a.clone().requires_grad_(True) if isinstance(a, torch.Tensor) and a.is_floating_point() else a
            for a in args]
    return fn(*args), args


def test_census_bits_numpy_equals_the_differentiable_torch_form():
    g = torch.Generator().manual_seed(3)
    grey = torch.rand(2, 1, 41, 67, generator=g)
    grey[:, :, :10] = 0.4  # flat: the soft threshold at 0
    for radius in (1, 2, 3):
        ref, (x, _) = _differentiable(matching.census_bits, grey, radius)
        got = np.stack([census.census_bits(a[0].numpy(), radius) for a in grey])
        np.testing.assert_allclose(got, ref.detach().numpy(), rtol=0, atol=1e-6)
        with torch.no_grad():  # without gradients the torch entry point is the numpy implementation
            np.testing.assert_array_equal(matching.census_bits(grey, radius).numpy(), got)
        ref.sum().backward()
        assert x.grad is not None and float(x.grad.abs().sum()) > 0


def test_local_cost_numpy_equals_the_differentiable_torch_form():
    g = torch.Generator().manual_seed(1)
    bl, br = torch.rand(2, 24, 37, 71, generator=g), torch.rand(2, 24, 37, 71, generator=g)
    d = torch.rand(2, 1, 37, 71, generator=g) * 30
    d[0, 0, 3, 5] = float("nan")  # NaN counts as outside
    d[1, 0, :2] = 80.0  # wholly outside
    offs = torch.arange(-4, 5, dtype=torch.float32)
    ref, (lb, rb, _, _) = _differentiable(matching.local_cost, bl, br, d, offs)
    got = np.stack([census.local_cost(a.numpy(), b.numpy(), e[0].numpy(), range(-4, 5))
                    for a, b, e in zip(bl, br, d, strict=True)])
    np.testing.assert_allclose(got, ref.detach().numpy(), rtol=0, atol=1e-6)
    assert got[0, :, 3, 5].tolist() == [1.0] * 9 and (got[1, :, :2] == 1.0).all()
    with torch.no_grad():
        np.testing.assert_array_equal(matching.local_cost(bl, br, d, offs).numpy(), got)
    ref.sum().backward()
    assert float(lb.grad.abs().sum()) > 0 and float(rb.grad.nan_to_num().abs().sum()) > 0  # NaN at the NaN disparity


def test_local_cost_is_the_same_for_any_chunk_and_thread_count(monkeypatch):
    import cv2

    rng = np.random.default_rng(4)
    bl, br = rng.random((24, 33, 50), dtype=np.float32), rng.random((24, 33, 50), dtype=np.float32)
    d = (rng.random((33, 50)) * 20).astype(np.float32)
    whole = census.local_cost(bl, br, d, range(-3, 4))
    n = cv2.getNumThreads()
    try:
        for chunk, threads in ((100, 1), (977, 2), (1 << 20, 2)):
            monkeypatch.setattr(census, "COST_CHUNK", chunk)
            cv2.setNumThreads(threads)
            np.testing.assert_array_equal(census.local_cost(bl, br, d, range(-3, 4)), whole)
    finally:
        cv2.setNumThreads(n)


def test_grey_numpy_equals_torch():
    img = torch.rand(2, 3, 9, 13, generator=torch.Generator().manual_seed(5))
    ref, _ = _differentiable(matching.to_grey, img)
    got = np.stack([census.to_grey(a.numpy())[None] for a in img])
    np.testing.assert_allclose(got, ref.detach().numpy(), rtol=0, atol=1e-7)
