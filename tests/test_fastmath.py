"""stereo_unc.classical.fastmath against numpy's float64 values, and its fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from stereo_unc.classical import fastmath


def _values(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((3, 37, 53)) * 8).astype(np.float32)


def test_exp_matches_float64_and_its_limits():
    x = _values()
    ref = np.exp(x.astype(np.float64))
    got = fastmath.exp(x)
    assert got.dtype == np.float32 and got.shape == x.shape
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    edge = fastmath.exp(np.array([-200.0, 0.0, 100.0, np.nan], np.float32))
    assert edge[0] == 0.0 and edge[1] == 1.0 and np.isinf(edge[2]) and np.isnan(edge[3])


def test_log_matches_float64_and_its_limits():
    x = np.abs(_values(1)) + np.float32(1e-3)
    np.testing.assert_allclose(fastmath.log(x), np.log(x.astype(np.float64)), atol=5e-7, rtol=1e-6)
    edge = fastmath.log(np.array([0.0, -1.0, 1.0], np.float32))
    assert np.isneginf(edge[0]) and np.isnan(edge[1]) and edge[2] == 0.0


@pytest.mark.parametrize("scale", [1e-9, 1e-4, 1.0, 1e3])
def test_log1p_is_accurate_also_for_tiny_values(scale):
    x = (np.abs(_values(2)) * np.float32(scale)).astype(np.float32)
    x[0, 0, :3] = [0.0, -0.5, 0.999]
    ref = np.log1p(x.astype(np.float64))
    got = fastmath.log1p(x)
    np.testing.assert_allclose(got, ref, rtol=5e-7, atol=1e-30)


def test_in_place_and_out_arguments():
    x = _values(3)
    ref = fastmath.exp(x)
    y = x.copy()
    assert fastmath.exp(y, out=y) is y
    np.testing.assert_array_equal(y, ref)
    out = np.empty_like(x)
    assert fastmath.log1p(np.abs(x), out=out) is out
    np.testing.assert_allclose(out, np.log1p(np.abs(x).astype(np.float64)), rtol=5e-7)


def test_a_values_result_does_not_depend_on_the_arrays_layout():
    x = _values(4)
    strided = x[:, :, ::2]  # not contiguous: copied, then the same kernel
    ref = fastmath.exp(np.ascontiguousarray(strided))
    np.testing.assert_array_equal(fastmath.exp(strided), ref)
    np.testing.assert_array_equal(fastmath.exp(x)[:, :, ::2], ref)
    out = np.empty((3, 37, 53), np.float32)[:, :, ::2]  # a strided out is filled from a copy
    assert fastmath.exp(strided, out=out) is out
    np.testing.assert_array_equal(out, ref)
    np.testing.assert_array_equal(fastmath.log1p(np.abs(x))[:, 5:9], fastmath.log1p(np.abs(x[:, 5:9])))


def test_other_dtypes_go_to_numpy():
    d = _values(5).astype(np.float64)
    assert fastmath.exp(d).dtype == np.float64
    np.testing.assert_array_equal(fastmath.exp(d), np.exp(d))
    np.testing.assert_array_equal(fastmath.log1p(np.abs(d)), np.log1p(np.abs(d)))
    assert fastmath.exp(np.empty((0, 3), np.float32)).shape == (0, 3)


def test_minimum_with_a_constant_and_power():
    x = _values(6)
    x[0, 0, :2] = [np.inf, -np.inf]
    np.testing.assert_array_equal(fastmath.minimum(x, 20.0), np.minimum(x, np.float32(20.0)))
    np.testing.assert_array_equal(fastmath.minimum(x[:, ::3], 1.5), np.minimum(x[:, ::3], np.float32(1.5)))
    pos = np.abs(_values(7)) + np.float32(1e-3)
    for c in (0.45, -0.4, 2.0):
        np.testing.assert_allclose(fastmath.power(pos, c), np.power(pos.astype(np.float64), c), rtol=2e-6)
    assert fastmath.power(pos.astype(np.float64), 0.5).dtype == np.float64
