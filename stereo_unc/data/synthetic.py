"""Procedural layered stereo renderer with exact ground truth.

A scene is a background surface plus many foreground layers (polygons, ellipses, smooth blobs, thin bars,
large slanted / curved surfaces). Each layer has an alpha matte with anti-aliased edges and a texture, both
defined on a *left-view canvas* that extends ``ceil(max_disp) + 2`` px past the right border of the left image
(the right view sees that far), and a disparity field ``d(x, y)`` in left coordinates (constant, affine or
quadratic, clipped to ``[min_disp, max_disp]`` and with ``|dd/dx| <= max_slope < 1`` so each layer maps
one-to-one into the right view).

Left view: per-pixel z-buffered "over" compositing of the layers (nearer = larger disparity wins). The exact
left ground-truth disparity is the field of the front-most layer whose alpha >= 0.5 at that pixel.

Right view: each layer is inverse-warped into right coordinates: for a right pixel ``xr`` the layer's left
position solves ``x = xr + d(x, y)`` (one Newton step is exact for affine fields, three are used for quadratic
ones), its alpha and texture are sampled bilinearly there, and its right disparity is ``d(x, y)``. The layers
are composited with the same z-buffer. So ``left[y, x]`` matches ``right[y, x - disp[y, x]]`` up to bilinear
resampling of the texture, except at anti-aliased layer edges.

Occlusion (``occ``): a left pixel is occluded if ``x - d < 0`` or if, at ``round(x - d)`` in the right view,
the front-most layer is a different and nearer one. ``occ_right`` is the symmetric mask of the right view
(including ``xr + d_r > W - 1``).

Camera differences (applied after the exact rendering, asymmetric between the views): gain, gamma, white
balance, blur, noise, and a sub-pixel vertical misalignment of the *right image only* (at most
``vertical_misalign_max`` px, default 0.5, varying linearly across the width like a tiny rotation). The
misalignment is the one place where the ground truth is no longer exact: the true match of a left pixel is at
``(x - d, y + dy(x))`` with ``|dy| <= vertical_misalign_max``; ``disp``/``occ`` ignore it on purpose (it
mimics the rectification error of real rigs). Specular-like highlights are added per view at inconsistent
positions (or in one view only); they carry no disparity.

Road-like scenes (``p_ground``, off by default): a ground plane below a horizon row whose disparity grows down the
image (up to ``ground_max_gy`` px per row, far steeper than ``max_slope`` allows elsewhere; dd/dx stays small),
asphalt-like grain with lane markings, under a far background, with foreground objects standing on it (their
disparity is the ground's at their bottom row). Windows (``p_window``, off by default): an inner region of a layer
whose content in both views moves with another, constant disparity (seen through glass or reflected), while the
ground truth stays the surface's, so matching there is wrong by construction and the right answer comes from the
surrounding surface. With both off no random number is drawn for them: earlier seeds render the same scenes.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from stereo_unc.data import textures as tx
from stereo_unc.errors import (
    DatasetError,
    InputNotFoundError,
    InvalidInputError,
    OptionError,
    OutputExistsError,
)

SHAPES: tuple[str, ...] = ("polygon", "ellipse", "blob", "thin", "surface")


@dataclass
class SynthConfig:
    """Parameters of the synthetic scene generator (defaults: 256x512 crops, disparities 0-160 px)."""

    height: int = 256
    width: int = 512
    min_disp: float = 0.0
    max_disp: float = 160.0
    #: the per-scene maximum disparity is drawn log-uniformly in [scene_max_disp_min, max_disp] ...
    scene_max_disp_min: float = 12.0
    #: ... except with this probability, when it is max_disp (large-disparity hard case)
    p_large_disp: float = 0.2
    n_layers: tuple[int, int] = (5, 16)  # foreground layers, inclusive range
    #: relative frequency of each foreground shape
    shape_weights: dict[str, float] = field(default_factory=lambda: {
        "polygon": 0.3, "ellipse": 0.2, "blob": 0.2, "thin": 0.15, "surface": 0.15})
    #: probability of constant / affine / quadratic disparity fields (rest: constant)
    p_affine: float = 0.5
    p_quadratic: float = 0.25
    max_slope: float = 0.35  # max |dd/dx| (and |dd/dy|) of any field, must be < 1
    # hard cases
    p_textureless: float = 0.12  # per layer: flat / gradient texture
    p_repetitive: float = 0.12  # per layer: stripes / checkers / tiled texture
    p_textureless_background: float = 0.1
    p_specular: float = 0.3  # per scene: add view-dependent highlights
    #: texture kind weights for the remaining layers
    texture_weights: dict[str, float] = field(default_factory=lambda: dict(tx.DEFAULT_WEIGHTS))
    # camera differences between views
    camera_effects: bool = True
    gain_max: float = 0.12  # per view multiplicative gain in [1 - g, 1 + g]
    gamma_max: float = 0.12  # per view gamma exp(U(-g, g))
    white_balance_max: float = 0.06  # per view, per channel multiplier in [1 - w, 1 + w]
    noise_max: float = 0.02  # per view Gaussian noise sigma in [0, noise_max] (image in [0, 1])
    blur_max: float = 0.9  # per view Gaussian blur sigma in [0, blur_max] px, with probability p_blur
    p_blur: float = 0.4
    vertical_misalign_max: float = 0.5  # right image only, |dy| <= this (px)
    # road-like scenes (0 = off, the default, which keeps every earlier seed's scene unchanged)
    #: per scene: a ground plane below a horizon, disparity growing down the image (d = lo + gy (y - y_h) +
    #: gx x), under a far background; foreground objects stand on it (see :func:`_ground_layer`)
    p_ground: float = 0.0
    ground_max_gy: float = 1.0  # max dd/dy of the ground plane (px per row); dd/dx stays small
    p_standing: float = 0.6  # in ground scenes, per foreground layer: stands on the ground (bottom touches it)
    #: per foreground layer: a "window": an inner region whose two views show see-through / reflected content
    #: that moves with another disparity, while the ground truth stays the surface (glass, mirrors, screens)
    p_window: float = 0.0

    def validate(self) -> None:
        """Raise OptionError on inconsistent values."""
        if self.height < 16 or self.width < 16:
            raise OptionError(f"synthetic crop must be at least 16x16, got {self.height}x{self.width}")
        if not (0.0 <= self.min_disp < self.max_disp):
            raise OptionError(f"need 0 <= min_disp < max_disp, got {self.min_disp}, {self.max_disp}")
        if not (0.0 < self.max_slope < 0.9):
            raise OptionError(f"max_slope must be in (0, 0.9), got {self.max_slope}")
        lo, hi = self.n_layers
        if lo < 0 or hi < lo:
            raise OptionError(f"n_layers must be a range (lo, hi) with 0 <= lo <= hi, got {self.n_layers}")
        for name in ("p_ground", "p_standing", "p_window"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise OptionError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        if not 0.0 < self.ground_max_gy <= 4.0:
            raise OptionError(f"ground_max_gy must be in (0, 4] px per row, got {self.ground_max_gy}")
        if self.vertical_misalign_max < 0 or self.vertical_misalign_max > 2.0:
            raise OptionError(f"vertical_misalign_max must be in [0, 2] px, got {self.vertical_misalign_max}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict of all fields."""
        d = asdict(self)
        d["n_layers"] = list(self.n_layers)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SynthConfig:
        """Inverse of :meth:`to_dict` (unknown keys raise OptionError)."""
        names = set(cls.__dataclass_fields__)
        unknown = set(d) - names
        if unknown:
            raise OptionError(f"unknown SynthConfig field(s): {', '.join(sorted(unknown))}")
        d = dict(d)
        if "n_layers" in d:
            d["n_layers"] = tuple(d["n_layers"])
        return cls(**d)


# ------------------------------------------------------------------------------------------ disparity fields


@dataclass
class _Field:
    """d(x, y) = d0 + gx u + gy v + qxx u^2 + qxy u v + qyy v^2 (u = x - cx, v = y - cy), clipped to
    [lo, hi]."""

    d0: float
    cx: float
    cy: float
    gx: float = 0.0
    gy: float = 0.0
    qxx: float = 0.0
    qxy: float = 0.0
    qyy: float = 0.0
    lo: float = 0.0
    hi: float = 1e9

    @property
    def quadratic(self) -> bool:
        return self.qxx != 0.0 or self.qxy != 0.0 or self.qyy != 0.0

    def raw(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = x - self.cx
        v = y - self.cy
        d = self.d0 + self.gx * u + self.gy * v
        if self.quadratic:
            d = d + self.qxx * u * u + self.qxy * u * v + self.qyy * v * v
        return d

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.clip(self.raw(x, y), self.lo, self.hi)

    def dx(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """d/dx of the clipped field (0 where clipped)."""
        u = x - self.cx
        g = self.gx + 2.0 * self.qxx * u + self.qxy * (y - self.cy)
        r = self.raw(x, y)
        return np.where((r > self.lo) & (r < self.hi), g, 0.0)

    def scale_variation(self, k: float) -> None:
        self.gx *= k
        self.gy *= k
        self.qxx *= k
        self.qxy *= k
        self.qyy *= k

    def fit(self, x0: float, y0: float, x1: float, y1: float, lo: float, hi: float, max_slope: float) -> None:
        """Shrink the variation so that |grad| <= max_slope and the range fits [lo, hi] on the box, then set
        d0 so that the field stays inside [lo, hi] (clipping handles what a coarse grid check misses)."""
        xs, ys = np.meshgrid(np.linspace(x0, x1, 9), np.linspace(y0, y1, 9))
        u, v = xs - self.cx, ys - self.cy
        gxs = self.gx + 2 * self.qxx * u + self.qxy * v
        gys = self.gy + 2 * self.qyy * v + self.qxy * u
        gmax = float(max(np.abs(gxs).max(), np.abs(gys).max()))
        if gmax > max_slope:
            self.scale_variation(max_slope / gmax)
        vals = self.raw(xs, ys) - self.d0
        span = float(vals.max() - vals.min())
        if span > (hi - lo) and span > 0:
            self.scale_variation((hi - lo) / span)
            vals = vals * ((hi - lo) / span)
        vmin, vmax = float(vals.min()), float(vals.max())
        self.d0 = float(np.clip(self.d0, lo - vmin, hi - vmax)) if hi - vmax >= lo - vmin else lo - vmin
        self.lo, self.hi = lo, hi


# ------------------------------------------------------------------------------------------ layers


@dataclass
class _Window:
    """See-through content inside a layer: ``alpha`` [h, w] on the layer's box; ``tex`` [h, wt, 3] on left-canvas
    columns ``tx0 .. tx0 + wt``; the content sits at constant disparity ``disp`` (the layer's GT does not)."""

    alpha: np.ndarray
    tex: np.ndarray
    tx0: int
    disp: float


@dataclass
class _Layer:
    x0: int  # bbox in left-canvas coordinates
    y0: int
    alpha: np.ndarray  # [h, w] float32 in [0, 1]
    tex: np.ndarray  # [h, w, 3] float32
    fld: _Field
    order: float  # painter's order key (median disparity)
    window: _Window | None = None

    @property
    def h(self) -> int:
        return self.alpha.shape[0]

    @property
    def w(self) -> int:
        return self.alpha.shape[1]


def _draw_mask(h: int, w: int, shape: str, rng: np.random.Generator) -> np.ndarray:
    """Anti-aliased alpha matte [h, w] float32 of a shape roughly filling the box."""
    sub = 16  # cv2 sub-pixel shift = 4 bits
    canvas = np.zeros((h, w), dtype=np.uint8)
    cx, cy = w / 2.0, h / 2.0
    if shape == "ellipse":
        axes = (max(1, int(w / 2 * sub * rng.uniform(0.85, 1.0))),
                max(1, int(h / 2 * sub * rng.uniform(0.85, 1.0))))
        cv2.ellipse(canvas, (int(cx * sub), int(cy * sub)), axes, 0.0, 0.0, 360.0, 255, -1, cv2.LINE_AA, 4)
    elif shape == "blob":
        n = tx.multiscale_noise(h, w, rng, min_scale=max(4.0, min(h, w) / 8.0), max_scale=min(h, w) / 2.0,
                                beta=1.0)
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xs - cx) / (w / 2.0)) ** 2 + ((ys - cy) / (h / 2.0)) ** 2
        f = n + 0.9 * (1.0 - r2) - 0.7
        # soft threshold with a ~1 px transition: divide by the gradient magnitude
        gy, gx = np.gradient(f)
        g = np.sqrt(gx * gx + gy * gy) + 1e-4
        return np.clip(f / g + 0.5, 0.0, 1.0).astype(np.float32)
    elif shape == "thin":
        # a thin bar spanning the box diagonal-ish; the box is built thin by the caller
        length = math.hypot(w, h) * rng.uniform(0.85, 1.0)
        width = float(rng.uniform(1.0, 5.0))
        ang = math.atan2(h, w) * (1 if rng.random() < 0.5 else -1)
        dx, dy = math.cos(ang), math.sin(ang)
        px, py = -dy, dx
        pts = []
        for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            pts.append((cx + s1 * dx * length / 2 + s2 * px * width / 2,
                        cy + s1 * dy * length / 2 + s2 * py * width / 2))
        poly = np.array([[[int(round(a * sub)), int(round(b * sub))] for a, b in pts]], dtype=np.int32)
        cv2.fillPoly(canvas, poly, 255, cv2.LINE_AA, 4)
    else:  # polygon or surface: random star-shaped polygon (surface: near-convex quad/pentagon)
        if shape == "surface":
            nv = int(rng.integers(4, 6))
            jitter = 0.15
        else:
            nv = int(rng.integers(3, 10))
            jitter = 0.5
        angles = np.sort(rng.uniform(0, 2 * math.pi, nv)) if shape != "surface" else (
            np.arange(nv) * 2 * math.pi / nv + rng.uniform(0, 2 * math.pi) + rng.uniform(-0.3, 0.3, nv))
        radii = 1.0 - jitter * rng.random(nv)
        pts = np.stack([cx + np.cos(angles) * radii * w / 2.0, cy + np.sin(angles) * radii * h / 2.0], axis=1)
        poly = np.round(pts * sub).astype(np.int32)[None]
        cv2.fillPoly(canvas, poly, 255, cv2.LINE_AA, 4)
    return canvas.astype(np.float32) * (1.0 / 255.0)


def _layer_texture(h: int, w: int, rng: np.random.Generator, cfg: SynthConfig) -> np.ndarray:
    r = rng.random()
    if r < cfg.p_textureless:
        kind = "flat" if rng.random() < 0.6 else "gradient"
    elif r < cfg.p_textureless + cfg.p_repetitive:
        kind = str(rng.choice(["stripes", "checkers", "repeated"]))
    else:
        return tx.sample_texture(h, w, rng, weights=cfg.texture_weights)
    return tx.sample_texture(h, w, rng, kind=kind)


def _random_field(rng: np.random.Generator, cfg: SynthConfig, d0: float, cx: float, cy: float,
                  extent: float, strong: bool = False) -> _Field:
    """Constant / affine / quadratic field centred on (cx, cy)."""
    f = _Field(d0=d0, cx=cx, cy=cy)
    r = rng.random()
    slope = cfg.max_slope * (1.0 if strong else 0.6)
    if r < cfg.p_affine + cfg.p_quadratic or strong:
        f.gx = float(rng.uniform(-slope, slope))
        f.gy = float(rng.uniform(-slope, slope))
        if strong or r >= cfg.p_affine:
            if r >= cfg.p_affine or rng.random() < 0.5:
                # curvature such that the gradient changes by up to ~slope across the extent
                q = slope / max(extent, 1.0)
                f.qxx = float(rng.uniform(-q, q))
                f.qyy = float(rng.uniform(-q, q))
                f.qxy = float(rng.uniform(-q, q) * 0.5)
    return f


def _build_scene(rng: np.random.Generator, cfg: SynthConfig) -> tuple[list[_Layer], int, float]:
    h_img, w_img = cfg.height, cfg.width
    lo = float(cfg.min_disp)
    if rng.random() < cfg.p_large_disp:
        scene_max = float(cfg.max_disp)
    else:
        a = max(min(cfg.scene_max_disp_min, cfg.max_disp), lo + 1.0)
        b = float(cfg.max_disp)
        scene_max = float(math.exp(rng.uniform(math.log(max(a, 1e-3)), math.log(max(b, a + 1e-3)))))
        scene_max = min(max(scene_max, lo + 1.0), cfg.max_disp)
    span = scene_max - lo
    wc = w_img + int(math.ceil(scene_max)) + 2
    layers: list[_Layer] = []

    ground = cfg.p_ground > 0 and rng.random() < cfg.p_ground  # no draw when off: old seeds stay the same
    # background surface: far part of the range, slanted or curved (farther still behind a ground plane)
    bg_hi = lo + span * float(rng.uniform(0.15, 0.5) if not ground else rng.uniform(0.02, 0.25))
    bg_d0 = float(rng.uniform(lo, bg_hi))
    bg = _random_field(rng, cfg, bg_d0, wc / 2.0, h_img / 2.0, max(wc, h_img), strong=rng.random() < 0.6)
    bg.fit(0, 0, wc - 1, h_img - 1, lo, bg_hi, cfg.max_slope)
    if rng.random() < cfg.p_textureless_background:
        bg_tex = tx.sample_texture(h_img, wc, rng, kind=str(rng.choice(["flat", "gradient"])))
    else:
        bg_tex = tx.sample_texture(h_img, wc, rng, weights=cfg.texture_weights)
    layers.append(_Layer(0, 0, np.ones((h_img, wc), np.float32), bg_tex, bg, order=-1e9))
    gfld = None
    if ground:
        glayer = _ground_layer(rng, cfg, wc, lo, scene_max)
        gfld = glayer.fld
        layers.append(glayer)

    shapes = [s for s in SHAPES if cfg.shape_weights.get(s, 0) > 0]
    sw = np.array([cfg.shape_weights[s] for s in shapes], dtype=np.float64)
    sw /= sw.sum()
    n_fg = int(rng.integers(cfg.n_layers[0], cfg.n_layers[1] + 1))
    for _ in range(n_fg):
        shape = shapes[int(rng.choice(len(shapes), p=sw))]
        # base disparity: nearer than the background most of the time
        d0 = float(lo + span * rng.uniform(0.1, 1.0) ** 0.7)
        if shape == "surface":
            bw = int(rng.uniform(0.3, 0.9) * w_img)
            bh = int(rng.uniform(0.3, 0.9) * h_img)
        elif shape == "thin":
            length = rng.uniform(0.15, 0.9) * math.hypot(w_img, h_img)
            ang = rng.uniform(0, math.pi)
            bw = max(3, int(abs(math.cos(ang)) * length) + 3)
            bh = max(3, int(abs(math.sin(ang)) * length) + 3)
        else:
            scale = math.exp(rng.uniform(math.log(0.06), math.log(0.6)))
            bw = max(4, int(scale * w_img * rng.uniform(0.5, 1.5)))
            bh = max(4, int(scale * h_img * 1.5 * rng.uniform(0.5, 1.5)))
        bw = min(bw, wc)
        bh = min(bh, h_img)
        # place so that it is visible in the left view or the right view: centre x in [0, W + d0)
        cx = float(rng.uniform(-0.3 * bw, w_img + d0 + 0.3 * bw))
        cy = float(rng.uniform(-0.3 * bh, h_img + 0.3 * bh))
        x0 = int(np.clip(round(cx - bw / 2), 0, wc - bw))
        y0 = int(np.clip(round(cy - bh / 2), 0, h_img - bh))
        fcx, fcy = x0 + bw / 2.0, y0 + bh / 2.0
        fld = _random_field(rng, cfg, d0, fcx, fcy, max(bw, bh), strong=shape == "surface")
        if gfld is not None and rng.random() < cfg.p_standing:
            fld = _standing_field(rng, cfg, gfld, fcx, y0 + bh - 1, fld)
        fld.fit(x0, y0, x0 + bw - 1, y0 + bh - 1, lo, scene_max, cfg.max_slope)
        alpha = _draw_mask(bh, bw, shape, rng)
        if float(alpha.max()) <= 0.0:
            continue
        tex = _layer_texture(bh, bw, rng, cfg)
        win = None
        if cfg.p_window > 0 and shape != "thin" and min(bw, bh) >= 12 and rng.random() < cfg.p_window:
            win = _window(rng, cfg, alpha, x0, y0, fld)
        layers.append(_Layer(x0, y0, alpha, tex, fld, order=float(fld(np.array(fcx), np.array(fcy))), window=win))
    layers[1:] = sorted(layers[1:], key=lambda la: la.order)
    return layers, wc, scene_max


def _road_texture(h: int, w: int, y_h: float, rng: np.random.Generator, cfg: SynthConfig) -> np.ndarray:
    """Ground texture [h, w, 3]: asphalt-like low-contrast grain (often) with lane markings converging to a
    vanishing point on the horizon row ``y_h``, or any texture of the generator."""
    if rng.random() < 0.4:
        return tx.sample_texture(h, w, rng, weights=cfg.texture_weights)
    base = float(rng.uniform(0.2, 0.6))
    amp = float(rng.uniform(0.03, 0.2))
    grain = tx.multiscale_noise(h, w, rng, min_scale=1.0, max_scale=float(rng.uniform(4.0, 64.0)))
    img = np.clip(base + amp * (grain - 0.5), 0.0, 1.0)[..., None] * (
        1.0 + rng.uniform(-0.05, 0.05, 3).astype(np.float32))[None, None, :]
    img = np.ascontiguousarray(np.clip(img, 0.0, 1.0), dtype=np.float32)
    if rng.random() < 0.7:
        marks = np.zeros((h, w), np.uint8)
        vx = float(rng.uniform(0.0, w))
        sub = 16
        for _ in range(int(rng.integers(1, 5))):
            xb = float(rng.uniform(-0.5 * w, 1.5 * w))  # where the line meets the bottom row
            half = float(rng.uniform(1.5, 8.0))  # half width at the bottom row; zero at the horizon
            top = max(y_h, 0.0)
            t = (top - y_h) / max(h - 1 - y_h, 1e-3)
            pts = [(vx + t * (xb - vx) - t * half, top), (vx + t * (xb - vx) + t * half, top),
                   (xb + half, h - 1.0), (xb - half, h - 1.0)]
            poly = np.array([[[int(round(a * sub)), int(round(b * sub))] for a, b in pts]], np.int32)
            cv2.fillPoly(marks, poly, 255, cv2.LINE_AA, 4)
        m = marks.astype(np.float32) / 255.0
        if rng.random() < 0.5:  # dashed: dashes evenly spaced in depth (1 / (y - y_h))
            yy = np.arange(h, dtype=np.float32)[:, None] - np.float32(y_h)
            depth = 1.0 / np.maximum(yy, 1.0)
            period = float(rng.uniform(0.02, 0.1))
            m = m * ((depth / period) % 1.0 < 0.5)
        img = img + m[..., None] * (float(rng.uniform(0.7, 1.0)) - img)
    return img


def _ground_layer(rng: np.random.Generator, cfg: SynthConfig, wc: int, lo: float, scene_max: float) -> _Layer:
    """A ground plane over the whole canvas below a horizon row y_h (possibly above the crop): the disparity
    rises from ``lo`` at the horizon to a large value at the bottom row (dd/dy up to ``ground_max_gy``) with a
    small dd/dx (camera roll), like a road seen from a vehicle. The far background hides it where it is nearer."""
    h = cfg.height
    y_h = float(rng.uniform(-0.3, 0.6) * h)
    d_bottom = lo + (scene_max - lo) * float(rng.uniform(0.35, 1.0))
    gy = min((d_bottom - lo) / max(h - 1 - y_h, 1.0), cfg.ground_max_gy)
    gx = float(rng.uniform(-0.04, 0.04)) * min(gy, 1.0)
    fld = _Field(d0=lo, cx=wc / 2.0, cy=y_h, gx=gx, gy=gy, lo=lo, hi=scene_max)
    rows = np.arange(h, dtype=np.float32)[:, None] - np.float32(y_h)
    alpha = np.broadcast_to(np.clip(rows - 1.0, 0.0, 1.0), (h, wc)).astype(np.float32)
    tex = _road_texture(h, wc, y_h, rng, cfg)
    return _Layer(0, 0, alpha, tex, fld, order=-1e8)


def _standing_field(rng: np.random.Generator, cfg: SynthConfig, ground: _Field, cx: float, y_bottom: float,
                    fallback: _Field) -> _Field:
    """Field of an object standing on the ground: its disparity is the ground's at its bottom row, constant
    (a fronto-parallel face) or gently slanted in x (a side face); ``fallback`` when that row is above the
    horizon (nothing to stand on)."""
    d = float(ground(np.array(cx), np.array(y_bottom)))
    if d <= ground.lo + 1.0:
        return fallback
    f = _Field(d0=d, cx=cx, cy=y_bottom)
    if rng.random() < 0.35:
        f.gx = float(rng.uniform(-0.5, 0.5) * cfg.max_slope)
    return f


def _window(rng: np.random.Generator, cfg: SynthConfig, alpha: np.ndarray, x0: int, y0: int,
            fld: _Field) -> _Window | None:
    """An inner region of a layer (half its box or less, inside its matte) showing tinted content at a constant
    disparity other than the surface's: what is seen through glass or reflected in it."""
    bh, bw = alpha.shape
    ww, wh = int(bw * rng.uniform(0.25, 0.7)), int(bh * rng.uniform(0.2, 0.6))
    if ww < 4 or wh < 4:
        return None
    wx, wy = int(rng.integers(0, bw - ww + 1)), int(rng.integers(0, bh - wh + 1))
    shape = "surface" if rng.random() < 0.6 else "ellipse"
    win = np.zeros((bh, bw), np.float32)
    win[wy:wy + wh, wx:wx + ww] = _draw_mask(wh, ww, shape, rng)
    win *= (alpha >= 0.99)
    if float(win.max()) <= 0.0:
        return None
    d_surf = float(fld(np.array(x0 + wx + ww / 2.0), np.array(y0 + wy + wh / 2.0)))
    d_win = d_surf * float(rng.uniform(0.1, 0.7)) if rng.random() < 0.8 else d_surf * float(rng.uniform(1.1, 1.4))
    d_win = float(min(d_win, fld.hi))
    # content columns u: x in the left view, xr + d_win in the right view (xr = x - d_surf(x) >= x - fld.hi)
    tx0 = int(math.floor(x0 - fld.hi - 2))
    wt = (x0 - tx0) + bw + int(math.ceil(d_win)) + 4
    tex = tx.sample_texture(bh, wt, rng, weights=cfg.texture_weights)
    tint = rng.uniform(0.0, 0.35, 3).astype(np.float32)
    mix = float(rng.uniform(0.4, 0.9))
    tex = np.ascontiguousarray(mix * tex + (1.0 - mix) * tint[None, None, :], dtype=np.float32)
    return _Window(win, tex, tx0, d_win)


# ------------------------------------------------------------------------------------------ rendering


def _composite(img: np.ndarray, zbuf: np.ndarray, ids: np.ndarray, sl: tuple[slice, slice], alpha: np.ndarray,
               tex: np.ndarray, disp: np.ndarray, idx: int) -> None:
    """Paint one layer (back-to-front order) with a z-test against the hard z-buffer, in place."""
    zb = zbuf[sl]
    ok = disp >= zb
    a = alpha * ok
    region = img[sl]
    region += a[..., None] * (tex - region)
    hard = ok & (alpha >= 0.5)
    zb[hard] = disp[hard]
    ids[sl][hard] = idx


def _solve_left_x(fld: _Field, xr: np.ndarray, y: np.ndarray) -> np.ndarray:
    """x with x - d(x, y) = xr (Newton; exact in one step for affine fields)."""
    x = xr + fld(xr + fld.d0, y)
    iters = 4 if fld.quadratic else 1
    for _ in range(iters):
        f = x - fld(x, y) - xr
        x = x - f / (1.0 - fld.dx(x, y))
    return x


def _render_views(layers: list[_Layer], cfg: SynthConfig, wc: int) -> dict[str, np.ndarray]:
    h, w = cfg.height, cfg.width
    left = np.zeros((h, w, 3), np.float32)
    right = np.zeros((h, w, 3), np.float32)
    zl = np.full((h, w), -np.inf, np.float32)
    zr = np.full((h, w), -np.inf, np.float32)
    idl = np.full((h, w), -1, np.int32)
    idr = np.full((h, w), -1, np.int32)
    for idx, la in enumerate(layers):
        ys = np.arange(la.y0, la.y0 + la.h, dtype=np.float32)
        # ---- left view: the layer's own grid, restricted to columns [0, w)
        lx0, lx1 = la.x0, min(la.x0 + la.w, w)
        if lx1 > lx0:
            xs = np.arange(lx0, lx1, dtype=np.float32)
            d = la.fld(xs[None, :], ys[:, None]).astype(np.float32, copy=False)
            if d.shape != (la.h, lx1 - lx0):
                d = np.broadcast_to(d, (la.h, lx1 - lx0))
            sl = (slice(la.y0, la.y0 + la.h), slice(lx0, lx1))
            _composite(left, zl, idl, sl, la.alpha[:, : lx1 - lx0], la.tex[:, : lx1 - lx0], d, idx)
        # ---- right view: inverse warp
        dmin, dmax = la.fld.lo, la.fld.hi
        rx0 = max(0, int(math.floor(la.x0 - dmax)) - 1)
        rx1 = min(w, int(math.ceil(la.x0 + la.w - 1 - dmin)) + 2)
        if rx1 <= rx0:
            continue
        xr = np.arange(rx0, rx1, dtype=np.float32)[None, :]
        yy = ys[:, None]
        xl = _solve_left_x(la.fld, xr, yy)
        if xl.shape != (la.h, rx1 - rx0):
            xl = np.broadcast_to(xl, (la.h, rx1 - rx0))
        dr = xl - xr
        mapx = np.ascontiguousarray(xl - np.float32(la.x0), dtype=np.float32)
        mapy = np.ascontiguousarray(np.broadcast_to(yy - np.float32(la.y0), mapx.shape), dtype=np.float32)
        a = cv2.remap(la.alpha, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        # texture: bilinear, replicated at the box border (alpha is 0 there anyway)
        t = cv2.remap(la.tex, mapx, mapy, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        sl = (slice(la.y0, la.y0 + la.h), slice(rx0, rx1))
        _composite(right, zr, idr, sl, a, t, dr, idx)
    for idx, la in enumerate(layers):
        if la.window is not None:
            _paint_window(left, right, idl, idr, zr, la, idx)
    # occlusion of the left view
    xs = np.arange(w, dtype=np.float32)[None, :]
    rows = np.arange(h)[:, None]
    xr = xs - zl
    out_l = xr < 0
    xri = np.clip(np.rint(xr), 0, w - 1).astype(np.int64)
    occ = out_l | ((idr[rows, xri] != idl) & (zr[rows, xri] > zl))
    xlp = xs + zr
    out_r = xlp > w - 1
    xli = np.clip(np.rint(xlp), 0, w - 1).astype(np.int64)
    occ_r = out_r | ((idl[rows, xli] != idr) & (zl[rows, xli] > zr))
    return {"left": left, "right": right, "disp": zl, "occ": occ, "disp_right": zr, "occ_right": occ_r}


def _paint_window(left: np.ndarray, right: np.ndarray, idl: np.ndarray, idr: np.ndarray, zr: np.ndarray,
                  la: _Layer, idx: int) -> None:
    """Paint a layer's window content where the layer is the visible one, in place: the window's outline moves
    with the surface (its matte is sampled at the surface's left position), its content with ``win.disp``."""
    win = la.window
    assert win is not None
    h, w = idl.shape
    rows = slice(la.y0, la.y0 + la.h)
    lx1 = min(la.x0 + la.w, w)
    if lx1 > la.x0:
        sl = (rows, slice(la.x0, lx1))
        a = win.alpha[:, : lx1 - la.x0] * (idl[sl] == idx)
        t = win.tex[:, la.x0 - win.tx0: lx1 - win.tx0]
        left[sl] += a[..., None] * (t - left[sl])
    vis = idr[rows] == idx
    if not vis.any():
        return
    xr = np.arange(w, dtype=np.float32)[None, :]
    yy = np.broadcast_to(np.arange(la.h, dtype=np.float32)[:, None], vis.shape)
    xl = np.where(vis, xr + zr[rows], -1e4).astype(np.float32)
    a = cv2.remap(win.alpha, np.ascontiguousarray(xl - np.float32(la.x0)), np.ascontiguousarray(yy),
                  cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0) * vis
    u = np.ascontiguousarray(np.broadcast_to(xr + np.float32(win.disp - win.tx0), vis.shape), dtype=np.float32)
    t = cv2.remap(win.tex, u, np.ascontiguousarray(yy), cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    right[rows] += a[..., None] * (t - right[rows])


# ------------------------------------------------------------------------------------------ effects


def _add_specular(img: np.ndarray, centres: list[tuple[float, float, float, float]]) -> None:
    """Screen-blend Gaussian highlights (cx, cy, sigma, intensity) into img in place."""
    h, w = img.shape[:2]
    for cx, cy, sig, inten in centres:
        r = int(3 * sig) + 1
        x0, x1 = max(0, int(cx) - r), min(w, int(cx) + r + 1)
        y0, y1 = max(0, int(cy) - r), min(h, int(cy) + r + 1)
        if x1 <= x0 or y1 <= y0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        g = inten * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sig * sig))
        reg = img[y0:y1, x0:x1]
        reg[...] = 1.0 - (1.0 - reg) * (1.0 - g[..., None])


def _specular(out: dict[str, np.ndarray], rng: np.random.Generator) -> None:
    h, w = out["disp"].shape
    n = int(rng.integers(1, 4))
    sl, sr = [], []
    for _ in range(n):
        cx, cy = float(rng.uniform(0, w)), float(rng.uniform(0, h))
        sig = float(math.exp(rng.uniform(math.log(2.0), math.log(18.0))))
        inten = float(rng.uniform(0.3, 1.0))
        d = float(out["disp"][int(cy), int(cx)])
        mode = rng.random()
        if mode < 0.25:
            sl.append((cx, cy, sig, inten))  # left only
        elif mode < 0.5:
            sr.append((cx - d, cy, sig, inten))  # right only
        else:  # both, at a view-dependent offset (not the surface's disparity)
            shift = float(rng.uniform(2.0, 20.0)) * (1 if rng.random() < 0.5 else -1)
            sl.append((cx, cy, sig, inten))
            sr.append((cx - d + shift, cy, sig, inten * float(rng.uniform(0.6, 1.0))))
    _add_specular(out["left"], sl)
    _add_specular(out["right"], sr)


def _camera(img: np.ndarray, rng: np.random.Generator, cfg: SynthConfig) -> np.ndarray:
    """Photometric camera model of one view: blur, white balance, gain, gamma, noise."""
    x = img
    if cfg.blur_max > 0 and rng.random() < cfg.p_blur:
        sig = float(rng.uniform(0.2, cfg.blur_max))
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=sig)
    wb = 1.0 + rng.uniform(-cfg.white_balance_max, cfg.white_balance_max, 3).astype(np.float32)
    gain = float(1.0 + rng.uniform(-cfg.gain_max, cfg.gain_max))
    x = np.clip(x * (wb * gain)[None, None, :], 0.0, 1.0)
    gamma = float(math.exp(rng.uniform(-cfg.gamma_max, cfg.gamma_max)))
    if abs(gamma - 1.0) > 1e-6:
        x = cv2.pow(np.ascontiguousarray(x, dtype=np.float32), gamma)
    sigma_n = float(rng.uniform(0.0, cfg.noise_max))
    if sigma_n > 0:
        x = x + sigma_n * rng.standard_normal(x.shape, dtype=np.float32)
    return x


def _vertical_misalign(img: np.ndarray, rng: np.random.Generator, vmax: float) -> np.ndarray:
    """Shift rows by dy(x) = a + b (x - W/2), |dy| <= vmax (bilinear)."""
    if vmax <= 0:
        return img
    h, w = img.shape[:2]
    a = float(rng.uniform(-vmax, vmax))
    room = vmax - abs(a)
    b = float(rng.uniform(-room, room)) / (w / 2.0)
    xs = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
    ys = np.arange(h, dtype=np.float32)[:, None] + (a + b * (xs - w / 2.0))
    return cv2.remap(img, xs, ys.astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------ public API


def render_pair(seed: int, cfg: SynthConfig | None = None) -> dict[str, np.ndarray]:
    """Render one synthetic rectified stereo pair, deterministic given ``seed``.

    Returns a dict with
      'left', 'right': uint8 [H, W, 3] RGB;
      'disp': float32 [H, W] exact left disparity in [min_disp, max_disp], left[y, x] ~ right[y, x - disp];
      'occ': bool [H, W], left pixel not visible in the right view (hidden by a nearer layer or x - d < 0);
      'disp_right': float32 [H, W] right disparity, right[y, x] ~ left[y, x + disp_right[y, x]];
      'occ_right': bool [H, W], right pixel not visible in the left view.
    With ``cfg.camera_effects`` the right image is also shifted vertically by at most
    ``cfg.vertical_misalign_max`` px (not reflected in the ground truth; see module docstring).
    """
    cfg = cfg or SynthConfig()
    cfg.validate()
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InvalidInputError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    layers, wc, _ = _build_scene(rng, cfg)
    out = _render_views(layers, cfg, wc)
    if cfg.p_specular > 0 and rng.random() < cfg.p_specular:
        _specular(out, rng)
    if cfg.camera_effects:
        out["left"] = _camera(out["left"], rng, cfg)
        right = _camera(out["right"], rng, cfg)
        out["right"] = _vertical_misalign(right, rng, cfg.vertical_misalign_max)
    return {
        "left": _to_u8(out["left"]),
        "right": _to_u8(out["right"]),
        "disp": out["disp"].astype(np.float32),
        "occ": out["occ"].astype(bool),
        "disp_right": out["disp_right"].astype(np.float32),
        "occ_right": out["occ_right"].astype(bool),
    }


def derive_seed(seed: int, index: int, stream: int = 0) -> int:
    """A 63-bit seed for item ``index`` of a named stream, independent of plain small-integer seeds."""
    state = np.random.SeedSequence([int(seed), int(index), int(stream), 0x5EED]).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1]))


_VALIDATION_STREAM = 0x7A1


def make_validation_set(n: int, cfg: SynthConfig | None = None,
                        seed: int = 12345) -> list[dict[str, np.ndarray]]:
    """A fixed synthetic validation set of ``n`` pairs (seeds derived from ``seed`` on a separate stream, so
    they do not collide with training seeds 0, 1, 2, ...)."""
    if n < 0:
        raise OptionError(f"validation set size must be >= 0, got {n}")
    cfg = cfg or SynthConfig()
    return [render_pair(derive_seed(seed, i, _VALIDATION_STREAM), cfg) for i in range(n)]


# ------------------------------------------------------------------------------------------ pools

_POOL_META = "pool.json"


def _pool_name(i: int) -> str:
    return f"pair_{i:06d}.npz"


def _write_one(args: tuple[str, int, int, dict[str, Any]]) -> str:
    folder, i, seed, cfgd = args
    cv2.setNumThreads(1)
    path = Path(folder) / _pool_name(i)
    if path.exists():
        return path.name
    sample = render_pair(seed, SynthConfig.from_dict(cfgd))
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **sample)
    os.replace(tmp, path)
    return path.name


def save_pool(directory: str | os.PathLike[str], n: int, cfg: SynthConfig | None = None, seed0: int = 0,
              workers: int = 1, overwrite: bool = False) -> list[Path]:
    """Pre-generate ``n`` pairs (seeds ``seed0 + i``) as compressed npz files ``pair_XXXXXX.npz`` in
    ``directory``, with ``pool.json`` recording the config. Resumable: files already present for the same
    config are kept. A different config in an existing pool raises OutputExistsError unless ``overwrite``."""
    if n < 0:
        raise OptionError(f"pool size must be >= 0, got {n}")
    if workers < 1:
        raise OptionError(f"workers must be >= 1, got {workers}")
    cfg = cfg or SynthConfig()
    cfg.validate()
    folder = Path(directory)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputExistsError(f"cannot create pool directory {folder}: {e.strerror}") from e
    meta = {"config": cfg.to_dict(), "seed0": int(seed0), "format": "stereo-unc synthetic pool v1"}
    meta_path = folder / _POOL_META
    old_n = 0
    if meta_path.exists():
        try:
            old = json.loads(meta_path.read_text())
        except (OSError, ValueError):
            old = None
        same = old is not None and old.get("config") == meta["config"] and old.get("seed0") == meta["seed0"]
        if same:
            old_n = int(old.get("n", 0))
        elif not overwrite:
            raise OutputExistsError(f"{meta_path} describes a different pool (config or seed0); "
                                    "use another directory or overwrite")
        else:
            for p in folder.glob("pair_*.npz"):
                p.unlink()
    elif any(folder.glob("pair_*.npz")) and not overwrite:
        raise OutputExistsError(f"{folder} holds pair_*.npz files without {_POOL_META}; "
                                "refusing to mix pools")
    meta["n"] = max(int(n), old_n)
    meta_path.write_text(json.dumps(meta, indent=1))
    jobs = [(str(folder), i, int(seed0) + i, cfg.to_dict()) for i in range(n)]
    if workers == 1:
        names = [_write_one(j) for j in jobs]
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            names = pool.map(_write_one, jobs, chunksize=4)
    return [folder / nm for nm in names]


class SynthPool(Sequence):
    """Lazy read-only view of a pool written by :func:`save_pool`: ``pool[i]`` loads one pair dict."""

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise InputNotFoundError(f"synthetic pool directory not found: {self.directory}")
        self.files = sorted(self.directory.glob("pair_*.npz"))
        self.files = [p for p in self.files if not p.name.endswith(".tmp.npz")]
        if not self.files:
            raise DatasetError(f"no pair_*.npz files in synthetic pool {self.directory}")
        meta_path = self.directory / _POOL_META
        self.meta: dict[str, Any] = json.loads(meta_path.read_text()) if meta_path.exists() else {}

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:  # type: ignore[override]
        path = self.files[i]
        try:
            with np.load(path) as z:
                return {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise InvalidInputError(f"corrupt synthetic pool file {path}: {e}") from e


def load_pool(directory: str | os.PathLike[str]) -> SynthPool:
    """Open a pool written by :func:`save_pool` (lazy; a Sequence of pair dicts usable as a torch Dataset)."""
    return SynthPool(directory)


# ------------------------------------------------------------------------------------------ preview


def colourise_disparity(disp: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """uint8 RGB [H, W, 3] turbo colour map of a disparity map (0 .. vmax; non-finite = black)."""
    d = np.nan_to_num(disp.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    vmax = float(vmax if vmax is not None else max(float(d.max()), 1e-6))
    u8 = np.clip(d / vmax * 255.0, 0, 255).astype(np.uint8)
    bgr = cv2.applyColorMap(u8, cv2.COLORMAP_TURBO)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    rgb[~np.isfinite(disp)] = 0
    return rgb


def preview_grid(samples: Sequence[dict[str, np.ndarray]], columns: int = 4) -> np.ndarray:
    """uint8 RGB grid: each sample is a 2x2 cell at half resolution
    [left | right] over [disparity colourised | left with occluded pixels in red]."""
    if not samples:
        raise InvalidInputError("preview_grid needs at least one sample")
    if columns < 1:
        raise OptionError(f"columns must be >= 1, got {columns}")
    cells = []
    for s in samples:
        left, right = s["left"], s["right"]
        h, w = left.shape[:2]
        dcol = colourise_disparity(s["disp"])
        occv = (left.astype(np.float32) * 0.5).astype(np.uint8)
        occv[s["occ"]] = (255, 0, 0)
        hh, hw = max(1, h // 2), max(1, w // 2)
        panels = [cv2.resize(p, (hw, hh), interpolation=cv2.INTER_AREA) for p in (left, right, dcol, occv)]
        cell = np.concatenate([np.concatenate(panels[:2], 1), np.concatenate(panels[2:], 1)], 0)
        cell = np.pad(cell, ((2, 2), (2, 2), (0, 0)), constant_values=255)
        cells.append(cell)
    ch = max(c.shape[0] for c in cells)
    cw = max(c.shape[1] for c in cells)
    cells = [np.pad(c, ((0, ch - c.shape[0]), (0, cw - c.shape[1]), (0, 0)), constant_values=255)
             for c in cells]
    rows = []
    for r in range(0, len(cells), columns):
        row = cells[r:r + columns]
        row += [np.full_like(cells[0], 255)] * (columns - len(row)) if len(cells) > columns else []
        rows.append(np.concatenate(row, 1))
    return np.concatenate(rows, 0)
