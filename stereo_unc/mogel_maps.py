"""MoG-EL per-pixel maps of raw head outputs, in numpy (no torch): the moments (the activations of
stereo_unc.mogel.from_parts with the alpha floor, the calibration of stereo_unc.mogel.rescale), the uncertainty
branch's log total variance that the cue head reads, and the row-chunked moment maps with the sums of the
image-level summary. Raw outputs are channel-first ``[4K, ...]``: ``[logits_1..K, nu_raw_1..K, alpha_raw_1..K,
beta_raw_1..K]``. The torch model and the lite runtime both take the branch's log variance from here.

``calibration_tail`` (``t``, 1 = none; read with ``getattr(cfg, "calibration_tail", 1.0)``): after the calibration,
each component's ``alpha -> t alpha`` and ``beta -> t beta`` (Student-t degrees of freedom times ``t``, the same
scale).

``calibration_texture_power`` (``c``, 0 = none; ``getattr(cfg, "calibration_texture_power", 0.0)``): the scale of
one image is ``calibration_scale * (T / TEXTURE_REF)^c`` (:func:`image_scale`), ``T`` the image's texture
(:func:`image_texture` of the working left view the network reads). Both runtimes compute it once per image and
pass it as the ``scale`` of :func:`moment_maps` and of stereo_unc.mogel.rescale / the interval half-widths; it is
one number per image, so each image's ranking of uncertainties is unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from stereo_unc.calibration_args import check_calibration, check_texture_power
from stereo_unc.classical import fastmath
from stereo_unc.classical.parallel import map_chunks
from stereo_unc.classical.resample import bilinear_rows

#: stereo_unc.mogel.EPS / ALPHA_MAX (Python floats: they take the dtype of the array they meet)
EPS = 1e-6
ALPHA_MAX = 1e4
#: raw values (4K x rows x W) per chunk of the full-resolution moments: the dozens of passes over a chunk stay in
#: the CPU's cache
CHUNK_VALUES = 1 << 20
#: the texture (grey levels) at which the texture factor of :func:`image_scale` is 1
TEXTURE_REF = 6.0
#: textures below this (grey levels; a flat or nearly flat image) count as this much
TEXTURE_FLOOR = 0.25


def image_texture(img: np.ndarray) -> float:
    """The texture of a uint8 RGB [H,W,3] (or grey [H,W]) image: the mean absolute difference of horizontally
    adjacent luma values (ITU-R 601 weights, as ``cv2.cvtColor(RGB2GRAY)`` rounds them), in grey levels."""
    import cv2

    if img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    if img.ndim != 2 or img.shape[1] < 2:
        raise ValueError(f"image_texture: expected an [H,W,3] or [H,W] image at least 2 px wide, got {img.shape}")
    g = img.astype(np.float32)
    return float(np.abs(g[:, 1:] - g[:, :-1]).mean(dtype=np.float64))


def texture_factor(texture: np.ndarray, texture_power: float) -> np.ndarray:
    """``(max(T, TEXTURE_FLOOR) / TEXTURE_REF)^texture_power`` of textures ``T`` (float64, elementwise): the
    factor :func:`image_scale` applies, for many images at once (stereo_unc.calibration fits it)."""
    check_texture_power(texture_power)
    t = np.asarray(texture, dtype=np.float64)
    if not (np.isfinite(t).all() and (t >= 0).all()):
        raise ValueError("texture_factor: textures must be finite and >= 0")
    return (np.maximum(t, TEXTURE_FLOOR) / TEXTURE_REF) ** float(texture_power)


def image_scale(scale: float, texture_power: float = 0.0, texture: float | None = None) -> float:
    """The calibration scale of one image: ``scale * (max(T, TEXTURE_FLOOR) / TEXTURE_REF)^texture_power`` for
    its texture ``T`` (:func:`image_texture`); ``scale`` itself when ``texture_power`` is 0. A texture is needed
    whenever the power is not 0."""
    check_texture_power(texture_power)
    if texture_power == 0.0:
        return float(scale)
    if texture is None:
        raise ValueError("image_scale: a texture-dependent calibration needs the image's texture")
    return float(scale) * float(texture_factor(np.float64(texture), texture_power))


def chunk_rows(k: int, w: int) -> int:
    """Output rows per chunk of :func:`branch_log_variance` and :func:`moment_maps` for K components and width W:
    about :data:`CHUNK_VALUES` raw values, at least one row."""
    return max(1, CHUNK_VALUES // (4 * int(k) * max(1, int(w))))


def softplus(x: np.ndarray) -> np.ndarray:
    """``F.softplus(x)`` (beta 1, threshold 20: ``x`` itself above 20), float32: ``log1p(exp(min(x, 20)))`` by
    stereo_unc.classical.fastmath (within 4e-7 relative of the float64 value), and ``x`` where that is larger
    (above 20, where the softplus of 20 rounds to 20; below, the softplus is above ``x``)."""
    u = fastmath.minimum(x, 20.0)
    fastmath.exp(u, out=u)
    fastmath.log1p(u, out=u)
    return np.maximum(u, x, out=u)


def log_softmax(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """``F.log_softmax(x, axis)``: ``x - max - log(sum(exp(x - max)))``."""
    z = x - x.max(axis, keepdims=True)
    return z - fastmath.log(fastmath.exp(z).sum(axis, keepdims=True))


@dataclass(frozen=True)
class PixelMoments:
    """stereo_unc.mogel.PixelMoments for one image: ``log_p``, ``p`` (its exp), ``aleatoric_k``, ``epistemic_k``
    [K, ...]; ``aleatoric``, ``epistemic`` [...]."""

    log_p: np.ndarray
    p: np.ndarray
    aleatoric_k: np.ndarray
    epistemic_k: np.ndarray
    aleatoric: np.ndarray
    epistemic: np.ndarray

    @property
    def component(self) -> np.ndarray:
        """``argmax_k p_k``, the FIRST of equal maxima (as ``log_p.max(1).indices``; :func:`first_argmax`)."""
        return first_argmax(self.log_p)


def first_argmax(x: np.ndarray) -> np.ndarray:
    """``x.argmax(0)`` of finite ``x`` [K, ...] as int16 (the first of equal maxima), by K whole-map comparisons
    (numpy's argmax along a leading axis visits one pixel at a time)."""
    if x.shape[0] > np.iinfo(np.int16).max:
        return x.argmax(0)
    best = x[0].copy()
    idx = np.zeros(x.shape[1:], np.int16)
    step = np.empty_like(idx)
    better = np.empty(x.shape[1:], bool)
    for k in range(1, x.shape[0]):
        np.greater(x[k], best, out=better)
        np.subtract(np.int16(k), idx, out=step)  # idx += better (k - idx): a masked write without numpy's slow one
        step *= better
        idx += step
        np.maximum(best, x[k], out=best)
    return idx


def pixel_moments(mog: np.ndarray, k: int, scale: float = 1.0, alpha_min: float = 1.0, power: float = 0.0,
                  tail: float = 1.0) -> PixelMoments:
    """Per-pixel uncertainties of raw outputs ``mog`` [4K, ...] (stereo_unc.mogel.pixel_moments): ``p`` the
    softmax of the logits, ``nu = softplus + EPS``, ``alpha = min(alpha_min + softplus + EPS, ALPHA_MAX)``, ``beta =
    softplus + EPS``; calibration ``beta -> f beta`` with ``f = scale^2`` or, with ``power``, ``scale^2 V^(2 power)``
    (V the pixel's total variance before it, stereo_unc.mogel.rescale); then the tail (module docstring).
    ``aleatoric = sum_k p_k beta_k / (alpha_k - 1)``, ``epistemic = sum_k p_k beta_k / (nu_k (alpha_k - 1))``.
    In the dtype of ``mog`` (float32 or float64)."""
    if k < 1 or mog.shape[0] != 4 * k:
        raise ValueError(f"pixel_moments: expected [4K = {4 * k}, ...] raw outputs, got {mog.shape}")
    check_calibration(scale, power, tail)
    logits, nu_raw, alpha_raw, beta_raw = mog[:k], mog[k : 2 * k], mog[2 * k : 3 * k], mog[3 * k :]
    log_p = log_softmax(logits, 0)
    p = fastmath.exp(log_p)
    nu = softplus(nu_raw) + EPS
    alpha = fastmath.minimum(float(alpha_min) + softplus(alpha_raw) + EPS, ALPHA_MAX)
    beta = softplus(beta_raw) + EPS
    s2 = float(scale * scale)
    if scale != 1.0 and power == 0.0:
        beta = beta * s2
    ale_k = beta / (alpha - 1.0)
    epi_k = ale_k / nu
    ale, epi = (p * ale_k).sum(0), (p * epi_k).sum(0)
    if power != 0.0:  # every variance is linear in beta: the per-pixel factor of rescale
        f2 = fastmath.power(ale + epi, 2.0 * power) * s2
        ale, epi = ale * f2, epi * f2
        ale_k, epi_k = ale_k * f2, epi_k * f2
    if tail != 1.0:  # alpha -> t alpha, beta -> t beta after the calibration
        t = float(tail)
        beta_cal = ale_k * (alpha - 1.0)
        ale_k = (t * beta_cal) / (t * alpha - 1.0)
        epi_k = ale_k / nu
        ale, epi = (p * ale_k).sum(0), (p * epi_k).sum(0)
    return PixelMoments(log_p=log_p, p=p, aleatoric_k=ale_k, epistemic_k=epi_k, aleatoric=ale, epistemic=epi)


def log_variance(mog: np.ndarray, k: int, alpha_min: float) -> np.ndarray:
    """``log(aleatoric + epistemic + 1e-6)`` of raw outputs [4K, ...], uncalibrated, as
    ``log(sum_k p_k beta_k / (alpha_k - 1) (1 + 1 / nu_k) + 1e-6)`` (stereo_unc.mogel.total_variance: the same sum,
    to float rounding, with fewer full-size passes)."""
    logits, nu_raw, alpha_raw, beta_raw = mog[:k], mog[k : 2 * k], mog[2 * k : 3 * k], mog[3 * k :]
    e = fastmath.exp(logits - logits.max(0, keepdims=True))
    nu = softplus(nu_raw) + EPS
    alpha = fastmath.minimum(np.float32(alpha_min) + softplus(alpha_raw) + EPS, ALPHA_MAX)
    beta = softplus(beta_raw) + EPS
    beta /= alpha - np.float32(1.0)
    beta *= np.float32(1.0) + np.float32(1.0) / nu
    beta *= e
    total = beta.sum(0) / e.sum(0)
    return fastmath.log(total + np.float32(1e-6))


def branch_log_variance(half: np.ndarray, k: int, alpha_min: float, size: tuple[int, int],
                        rows: Callable[[int, int], np.ndarray] | None = None, chunk: int | None = None,
                        crop: tuple[int, int] | None = None) -> np.ndarray:
    """The log total variance of a head's 1/2-resolution raw output ``half`` [4K,H/2,W/2] after its bilinear
    upsampling to ``size`` [H,W] (exactly twice the size), ``chunk`` output rows at a time (None:
    :func:`chunk_rows`); ``rows(r0, r1)`` gives
    those rows of the upsampled map (None: stereo_unc.classical.resample.bilinear_rows of ``half``). ``crop``
    (h, w): only the top left h x w of the map is computed and returned (each output pixel depends on its own
    bilinear weights only); None: all of it."""
    hh, ww = int(size[0]), int(size[1])
    if (hh, ww) != (2 * half.shape[-2], 2 * half.shape[-1]):
        raise ValueError(f"branch_log_variance: size {hh}x{ww} is not twice {half.shape[-2:]}")
    oh, ow = (hh, ww) if crop is None else (int(crop[0]), int(crop[1]))
    if not (0 < oh <= hh and 0 < ow <= ww):
        raise ValueError(f"branch_log_variance: crop {oh}x{ow} is not inside {hh}x{ww}")
    step = chunk_rows(k, ww) if chunk is None else int(chunk)
    out = np.empty((oh, ow), np.float32)
    if rows is None:
        def rows(r0: int, r1: int) -> np.ndarray:
            return bilinear_rows(half, (hh, ww), r0, r1)

    def one(r0: int) -> None:
        r1 = min(oh, r0 + step)
        out[r0:r1] = log_variance(rows(r0, r1)[..., :ow], k, alpha_min)

    map_chunks(one, range(0, oh, step))
    return out


def moment_maps(rows: Callable[[int, int], np.ndarray], h: int, w: int, k: int, core: tuple[int, int] | None,
                sums: dict[str, np.ndarray], scale: float, power: float, alpha_min: float,
                tail: float = 1.0) -> dict[str, np.ndarray]:
    """Aleatoric, epistemic and component maps of one image [H,W], :func:`chunk_rows` rows at a time from
    ``rows(r0, r1)`` (the raw parameters of those rows, [4K, r1 - r0, W]), and into ``sums`` the float64 sums over
    the ``core`` rows that the image-level summary needs (``n``, ``p``, ``epi_k``, ``ale_k``, ``ent``)
    (stereo_unc.inference.predictor.Predictor._moment_maps)."""
    ale = np.empty((h, w), np.float32)
    epi = np.empty((h, w), np.float32)
    comp = np.empty((h, w), np.int16)
    c0, c1 = core if core is not None else (0, h)
    step = chunk_rows(k, w)

    def one(r0: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
        r1 = min(h, r0 + step)
        m = pixel_moments(rows(r0, r1), k, scale, alpha_min=alpha_min, power=power, tail=tail)
        ale[r0:r1] = m.aleatoric
        epi[r0:r1] = m.epistemic
        comp[r0:r1] = m.component
        a, b = max(r0, c0) - r0, min(r1, c1) - r0  # the core rows inside this chunk
        if b <= a:
            return None
        p = m.p[:, a:b]

        def total(v: np.ndarray) -> np.ndarray:  # per component: pairwise sums along rows, float64 across them
            return v.sum(-1).sum(-1, dtype=np.float64)

        return (total(p), total(m.epistemic_k[:, a:b]), total(m.aleatoric_k[:, a:b]),
                -float(total(p * m.log_p[:, a:b]).sum()))

    acc = {key: np.zeros(k, np.float64) for key in ("p", "epi_k", "ale_k")}
    ent = 0.0
    for part in map_chunks(one, range(0, h, step)):  # summed in chunk order, whatever the threads
        if part is not None:
            acc["p"] += part[0]
            acc["epi_k"] += part[1]
            acc["ale_k"] += part[2]
            ent += part[3]
    sums["n"] = np.array([(c1 - c0) * w], dtype=np.float64)
    sums.update(acc)
    sums["ent"] = np.array([ent])
    return {"aleatoric": ale, "epistemic": epi, "components": comp}


def ensemble_split(aleatoric: np.ndarray, epistemic: np.ndarray, ens_var: np.ndarray,
                   novelty: float = 0.0) -> dict[str, np.ndarray]:
    """The aleatoric / epistemic split of a model with a refinement ensemble (HybridConfig.members), from MoG-EL's
    calibrated moments (``aleatoric`` + ``epistemic`` = the total variance V of Eq. ``uncertainty``) and the
    variance of the ensemble's disparities ``ens_var`` (stereo_unc.cue_hybrid.ensemble_variance), all [H,W] px^2.

    MoG-EL's own split (E[sigma^2] against E[sigma^2] / nu) rests on the evidence nu, which one label per pixel
    does not pin down. Here the total stays V (so the intervals and their coverage are unchanged) and is split by
    what the members disagree on: e = min(ens_var, V), the spread that the networks' training leaves open
    (content and conditions unlike it); V - e is what stays when the networks agree (sensor noise, occlusion,
    ambiguous matches). ``novelty`` (``n`` in [0, 1), stereo_unc.novelty: how far the image lies outside the
    training images) moves that fraction of the agreed part too: epistemic = e + n (V - e), aleatoric =
    (1 - n) (V - e). Returns ``aleatoric`` and ``epistemic`` so split, float32, and MoG-EL's own maps as
    ``mogel_aleatoric`` / ``mogel_epistemic``."""
    if not 0.0 <= novelty < 1.0:
        raise ValueError(f"ensemble_split: novelty must be in [0, 1), got {novelty}")
    total = aleatoric.astype(np.float64) + epistemic
    e = np.minimum(ens_var.astype(np.float64), total)
    with np.errstate(invalid="ignore"):
        a = np.where(np.isposinf(total), np.inf, total - e)
    if novelty:
        e = e + novelty * a
        a = a * (1.0 - novelty)
    return {"aleatoric": a.astype(np.float32), "epistemic": e.astype(np.float32),
            "mogel_aleatoric": aleatoric, "mogel_epistemic": epistemic}
