"""Calibrate a model's predictive distribution on the real-dev TRAIN scenes, per kind of scene.

A single scale fitted on KITTI and Middlebury together left the two kinds on opposite sides of nominal
(validation 68 % coverage: KITTI 65 %, Middlebury 77 %). Middlebury's variances are larger on average, and a
variance-dependent factor ``scale * V^power`` (stereo_unc.mogel.rescale) can widen small variances more than
large ones, which a single scale cannot; the ranking of uncertainties does not change (``power > -1/2``).
``(scale, power)`` is fitted by stereo_unc.calibration.fit_scale_power: the smallest worst coverage error over
{KITTI, Middlebury} x {68 %, 95 %}, on a random subset of GT pixels of the clean train scenes (the split of
docs/realdev_split.md; validation scenes are never read here).

    python -m stereo_unc.training.real_calibration --weights default --root ../shared/data/real-dev \\
        --out weights.pt [--per-scene 10000] [--overwrite]
        [--conditions clean,scale:0.5,scale:0.75,grey --texture --stats DIR]

writes the same weights with ``calibration_scale`` / ``calibration_power`` set and prints the fit as JSON.
``--conditions``: the train scenes also rescaled (``scale:F``, stereo_unc.training.realdev.rescale, automatic
range), made grey (``grey``: luma in three channels) or corrupted (a stereo_unc.classical.corrupt spec), every
(kind, condition) a group of its own in the fit. ``--texture``: also fit the per-image texture power
(``calibration_texture_power``, stereo_unc.mogel_maps.image_scale), from the texture of each image's working left
view. ``--stats DIR``: each scene's sampled parameters are kept there, so that an interrupted run resumes.
With ``--cache DIR`` (weights with a cue head, a stereo_unc.training.cue_fit cache) the parameters come from the
cached clean train scenes instead of new predictions: for a source fine-tuned on the train split, an out-of-fold
cache (``cue_fit cache --fold``) gives the errors of scenes the source did not see.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stereo_unc import mogel

FIELDS = ("logits", "p", "gamma", "nu", "alpha", "beta")
#: the variance powers and texture powers a --texture fit searches (stereo_unc.calibration.fit_scale_power)
POWERS_FINE = tuple(round(0.025 * i, 3) for i in range(17))  # 0 .. 0.4
TEXTURE_POWERS = tuple(round(-0.7 + 0.05 * i, 3) for i in range(17))  # -0.7 .. 0.1


Collected = tuple[mogel.MoGParams, torch.Tensor, np.ndarray, list[str]]


def _gather(scenes: Iterable[tuple[str, str, mogel.MoGParams, np.ndarray]], per_scene: int, seed: int) -> Collected:
    """``per_scene`` random GT pixels of each (kind, name, params [1,H,W,K] or [H,W,K], GT [H,W]) scene: flat
    params [n, K], GT [n], kind labels [n] and the scene names."""
    rng = np.random.default_rng(seed)
    parts: dict[str, list[torch.Tensor]] = {f: [] for f in FIELDS}
    ys, kinds, names = [], [], []
    for kind, name, params, gt in scenes:
        ok = np.flatnonzero(np.isfinite(gt).ravel())
        pick = torch.from_numpy(np.sort(rng.choice(ok, size=min(per_scene, ok.size), replace=False)))
        for f in FIELDS:
            t = getattr(params, f)
            parts[f].append(t.reshape(-1, t.shape[-1])[pick])
        ys.append(torch.from_numpy(gt.ravel()[pick.numpy()]).float())
        kinds += [kind] * len(pick)
        names.append(f"{kind}/{name}")
    return mogel.MoGParams(**{f: torch.cat(parts[f]) for f in FIELDS}), torch.cat(ys), np.array(kinds), names


def collect(weights: str, root: str | Path, per_scene: int = 10_000, seed: int = 0,
            threads: int | None = None) -> Collected:
    """Uncalibrated MoG-EL parameters at ``per_scene`` random GT pixels of every clean train scene: flat
    params [n, K], GT [n], kind labels [n] and the scene names read."""
    from stereo_unc.training.realdev import split

    pred = raw_predictor(weights, threads)

    def scenes() -> Iterator[tuple[str, str, mogel.MoGParams, np.ndarray]]:
        for s in split(root)["train"]:
            left, right, gt = s.load()
            out = pred.predict(left, right, keep_params=True)
            assert out.params is not None
            yield s.kind, s.name, out.params, gt

    return _gather(scenes(), per_scene, seed)


def raw_predictor(weights: str, threads: int | None = None) -> Any:
    """A Predictor of ``weights`` that outputs the uncalibrated predictive distribution."""
    from stereo_unc.inference.predictor import Predictor

    pred = Predictor(weights, threads=threads)
    pred.calibration_scale, pred.calibration_power, pred.calibration_tail = 1.0, 0.0, 1.0
    pred.calibration_texture_power = 0.0
    return pred


def grey(img: np.ndarray) -> np.ndarray:
    """An RGB uint8 image as grey (luma) in three equal channels, as KITTI 2012 and ETH3D ship theirs."""
    import cv2

    return np.repeat(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)


def condition_pair(scene: Any, condition: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, int | None]:
    """(left, right, GT, max_disp) of a real-dev scene under ``condition``: ``clean``, ``grey``, ``scale:F``
    or a corruption spec (stereo_unc.training.realdev.copy_of); KITTI at max_disp 192 except rescaled, where the
    range pass chooses (as the benchmarks score them, stereo_unc.training.cue_fit.cache_range)."""
    from stereo_unc.training.cue_fit import cache_range
    from stereo_unc.training.realdev import copy_of

    if condition == "grey":
        left, right, gt = scene.load()
        return grey(left), grey(right), gt, cache_range(scene.kind, None)
    spec = None if condition == "clean" else condition
    left, right, gt = copy_of(scene, spec)
    return left, right, gt, cache_range(scene.kind, spec)


def working_texture(pred: Any, left: np.ndarray, right: np.ndarray) -> float:
    """The texture the predictor's calibration reads for this pair: stereo_unc.mogel_maps.image_texture of the
    left view after the photometric steps of its pipeline."""
    from stereo_unc.classical.photometric import prepare_pair
    from stereo_unc.mogel_maps import image_texture

    return image_texture(prepare_pair(left, right, {}, steps=pred.pipeline.photometric)[0])


def collect_conditions(weights: str, root: str | Path, conditions: tuple[str, ...], per_scene: int = 10_000,
                       seed: int = 0, threads: int | None = None,
                       stats: str | Path | None = None) -> tuple[Collected, np.ndarray]:
    """As :func:`collect`, for every train scene under every condition (:func:`condition_pair`): the kind
    labels become ``kind/condition``; also each target's image texture (:func:`working_texture`). ``stats``: a
    folder where each (scene, condition)'s sample is kept and read back (resumable)."""
    from stereo_unc.training.realdev import split

    pred = raw_predictor(weights, threads)
    textures: list[np.ndarray] = []

    def scenes() -> Iterator[tuple[str, str, mogel.MoGParams, np.ndarray]]:
        rng = np.random.default_rng(seed)
        for cond in conditions:
            for s in split(root)["train"]:
                group, name = f"{s.kind}/{cond}", f"{s.name}@{cond}"
                path = Path(stats, f"{s.kind}-{name.replace(':', '-')}.npz") if stats else None
                if path is not None and path.is_file():
                    z = np.load(path)
                    params = mogel.MoGParams(**{f: torch.from_numpy(z[f]) for f in FIELDS})
                    textures.append(np.full(len(z["gt"]), float(z["texture"])))
                    yield group, name, params, z["gt"]
                    continue
                left, right, gt, md = condition_pair(s, cond)
                out = pred.predict(left, right, max_disp=md, keep_params=True)
                assert out.params is not None
                one, y, _, _ = _gather([(group, name, out.params, gt)], per_scene, int(rng.integers(2**31)))
                tex = working_texture(pred, left, right)
                if path is not None:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    tmp = path.with_name(f".{path.stem}.part.npz")
                    np.savez(tmp, gt=y.numpy(), texture=tex, **{f: getattr(one, f).numpy() for f in FIELDS})
                    tmp.replace(path)
                textures.append(np.full(len(y), tex))
                yield group, name, one, y.numpy()

    got = _gather(scenes(), per_scene, seed)
    return got, np.concatenate(textures)


def collect_cached(weights: str, cache: str | Path, per_scene: int = 10_000, seed: int = 0) -> Collected:
    """As :func:`collect`, from the clean train scenes of a cue_fit cache through the cue head of ``weights``."""
    from stereo_unc.errors import DatasetError, WeightsError
    from stereo_unc.training.cue_fit import load_cached, predict_head
    from stereo_unc.weights import load_weights

    model = load_weights(weights).model
    if getattr(model, "cue", None) is None:
        raise WeightsError(f"--cache needs weights with a cue head; {weights} has none")
    cfg = model.cfg
    alt = str(getattr(cfg, "cue_alt", "kept"))
    paths = sorted(p for p in Path(cache, "train").glob("*.npz") if "@" not in p.name)
    if not paths:
        raise DatasetError(f"no clean train scenes under {Path(cache, 'train')}")

    def scenes() -> Iterator[tuple[str, str, mogel.MoGParams, np.ndarray]]:
        for path in paths:
            s = load_cached(path)
            yield s.kind, s.name, predict_head(model.cue, s, int(cfg.K), float(cfg.alpha_min), alt=alt)[0], s.gt

    return _gather(scenes(), per_scene, seed)


def tail_grid(alpha_min: float, step: float = 0.1) -> tuple[float, ...]:
    """The tail factors the fit may choose (stereo_unc.mogel.rescale): from the smallest multiple of ``step`` that
    keeps a component at the alpha floor at >= 2.4 degrees of freedom (``t >= 1.2 / alpha_min``: its variance at
    most 6 squared Student-t scales, against 2 at ``alpha_min = 2`` untailed) up to 1 (no change)."""
    lo = math.ceil(1.2 / alpha_min / step - 1e-9) * step
    return tuple(round(float(t), 4) for t in np.arange(lo, 1.0 + 1e-9, step)) if lo <= 1.0 else (1.0,)


def export(weights: str, out: str | Path, scale: float, power: float, meta: dict[str, Any],
           overwrite: bool = False, tail: float = 1.0, texture_power: float = 0.0) -> str:
    """The weights of ``weights`` with the calibration set, saved to ``out``; returns the sha256."""
    from stereo_unc.errors import OutputExistsError
    from stereo_unc.io.checkpoint import save_atomic
    from stereo_unc.weights import get_record, sha256_file

    out = Path(out)
    if out.exists() and not overwrite:
        raise OutputExistsError(f"{out} exists; pass --overwrite to replace it")
    path = Path(weights) if Path(weights).is_file() else get_record(weights).installed_path
    src = torch.load(path, map_location="cpu", weights_only=False)
    cfg = {**src["model_config"], "calibration_scale": float(scale), "calibration_power": float(power),
           "calibration_tail": float(tail), "calibration_texture_power": float(texture_power)}
    save_atomic({**src, "model_config": cfg, "meta": {**(src.get("meta") or {}), "real_calibration": meta}}, out)
    return sha256_file(out)


def _alpha_min(weights: str) -> float:
    from stereo_unc.weights import load_weights

    return float(getattr(getattr(load_weights(weights).model, "cfg", None), "alpha_min", 1.0))


def main(argv: list[str] | None = None) -> None:
    from stereo_unc.calibration import fit_scale_power

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--root", required=True, help="the real-dev folder")
    ap.add_argument("--out", required=True)
    ap.add_argument("--per-scene", type=int, default=10_000)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--no-tail", action="store_true", help="fit scale and power only (tail factor 1)")
    ap.add_argument("--cache", default=None, help="a cue_fit cache: its clean train scenes through the cue head")
    ap.add_argument("--conditions", default=None,
                    help="comma-separated: the train scenes under each (clean, grey, scale:F, a corruption spec)")
    ap.add_argument("--texture", action="store_true", help="also fit the per-image texture power (--conditions)")
    ap.add_argument("--stats", default=None, help="keep / resume each scene's sample in this folder (--conditions)")
    a = ap.parse_args(argv)
    if (a.texture or a.stats) and not a.conditions:
        raise SystemExit("error: --texture and --stats need --conditions")
    if a.conditions and a.cache:
        raise SystemExit("error: --conditions predicts the scenes itself; it does not read a --cache")
    if Path(a.out).exists() and not a.overwrite:
        raise SystemExit(f"error: {a.out} exists; pass --overwrite to replace it")
    from stereo_unc.errors import StereoUncError

    textures = None
    try:
        if a.conditions:
            conds = tuple(c.strip() for c in a.conditions.split(",") if c.strip())
            (params, y, kinds, names), textures = collect_conditions(a.weights, a.root, conds, a.per_scene,
                                                                     threads=a.threads, stats=a.stats)
        elif a.cache:
            params, y, kinds, names = collect_cached(a.weights, a.cache, a.per_scene)
        else:
            params, y, kinds, names = collect(a.weights, a.root, a.per_scene, threads=a.threads)
    except StereoUncError as e:
        raise SystemExit(f"error: {e}") from None
    tails = (1.0,) if a.no_tail else tail_grid(_alpha_min(a.weights))
    if a.texture:
        cal = fit_scale_power(params, y, kinds, powers=POWERS_FINE, tails=tails, texture=textures,
                              texture_powers=TEXTURE_POWERS, product_solver=True)
    else:
        cal = fit_scale_power(params, y, kinds, tails=tails)
    meta = {**cal.to_dict(), "tails_searched": list(tails), "scenes": names, "split": "docs/realdev_split.md (train)",
            "per_scene": a.per_scene, **({"cache": str(a.cache)} if a.cache else {}),
            **({"conditions": a.conditions} if a.conditions else {})}
    digest = export(a.weights, a.out, cal.scale, cal.power, meta, overwrite=a.overwrite, tail=cal.tail,
                    texture_power=cal.texture_power)
    print(json.dumps({"sha256": digest, **meta}, indent=2))


if __name__ == "__main__":
    main()
