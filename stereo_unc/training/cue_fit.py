"""Fit a classical-cue uncertainty head (stereo_unc.models.cues.CueHead) on real pairs with GT.

The source model (an SGBM-prior hybrid with an uncertainty branch) is frozen: its disparity gamma is not
touched. Per training scene the cue maps, gamma and the GT are computed once (:func:`cache_scene`); the head is
then trained on random crops with the MoG-EL loss (paper Eq. ``viewloss``: NLL + lam * regulariser, mean fixed
to gamma; with ``blend`` the blended disparity, plus smooth-L1) and selected on the validation scenes by the mean
over datasets of Spearman(total variance, |error|) minus EPE / EPE(SGBM's kept matches, devkit-filled).
The calibration scale of the predictive distribution (stereo_unc.calibration.fit_scale) is fitted on the
training scenes. :func:`export` writes weights whose model is the source plus the head (``cue_head = True``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stereo_unc import mogel
from stereo_unc.models.cues import CueHead
from stereo_unc.models.hybrid import blend_disparity, kept_prior_fill
from stereo_unc.training.data import crop_origin

#: index of SGBM's validity among the cue channels (stereo_unc.models.cues.cue_features)
CUE_VALID = 4

#: the frozen model the cue head is fitted on (the previous default: synthetic-only disparity + uncertainty branch)
SOURCE = "mogel-hybrid-sgbm-robust-unc-k20"


@dataclass
class CachedScene:
    """What the head trains on: cue maps (float16 [C,H,W]), gamma, GT (float32 [H,W], GT inf = none) and the
    SGBM prior d0 (float32 [H,W]; the blend output moves the answer between d0 and gamma)."""

    kind: str
    name: str
    cues: np.ndarray
    gamma: np.ndarray
    gt: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    d0: np.ndarray | None = None
    alt: np.ndarray | None = None  # derived from d0 (alt_of), not saved
    comp: np.ndarray | None = None  # the comparator's disparity (add_comparator), float32 [H,W]
    refine_in: np.ndarray | None = None  # the refinement input maps, float16 [C2,H,W] (training.adapt_refine)


@dataclass(frozen=True)
class FitConfig:
    """Head training settings (defaults: the shipped recipe)."""

    K: int = 20  # noqa: N815 - the paper's symbol
    width: int = 24
    steps: int = 3000
    batch: int = 4
    crop_h: int = 192
    crop_w: int = 320
    lr: float = 2e-3
    lam: float = 0.05
    alpha_min: float = 2.0
    val_every: int = 250
    seed: int = 0
    blend: bool = False  # also learn the prior / refinement weight (HybridConfig.cue_blend)
    w_l1: float = 0.5  # with blend: weight of smooth-L1(final disparity, GT) beside the MoG-EL loss
    max_pixels: int = 8192  # GT pixels per crop that enter the loss
    alt: str = "kept"  # the blend's other end (HybridConfig.cue_alt): "kept" or "comparator"
    w_teach: float = 2.0  # with a teacher: weight of smooth-L1(final disparity, the teacher's final disparity)


def cue_model(source: str = SOURCE, width: int = 24, blend: bool = False,
              alt: str = "kept") -> tuple[Any, dict[str, Any]]:
    """The source weights' model rebuilt with a (fresh) cue head; returns (model, its config dict)."""
    from stereo_unc.models.registry import create_model
    from stereo_unc.weights import load_weights

    lw = load_weights(source)
    src = lw.model
    cfg = {**src.cfg.to_dict(), "cue_head": True, "cue_width": width, "cue_blend": blend}
    if alt != "kept":
        cfg["cue_alt"] = alt
    model = create_model("hybrid-sgbm", cfg)
    missing, unexpected = model.load_state_dict(src.state_dict(), strict=False)
    if unexpected or any(not k.startswith("cue.") for k in missing):
        raise RuntimeError(f"source {source!r} does not fit a cue model: missing {missing}, unexpected {unexpected}")
    return model.eval(), cfg


def cache_scene(predictor: Any, left: np.ndarray, right: np.ndarray, gt: np.ndarray, max_disp: int | None,
                kind: str, name: str, refine_inputs: bool = False) -> CachedScene:
    """Run the frozen model once on a pair and keep its cue maps and gamma (the model must have a cue head); with
    ``refine_inputs`` also the refinement's input maps."""
    pred, maps = predictor.predict_cues(left, right, max_disp=max_disp)
    cues = maps["cues"].astype(np.float16)
    d0 = maps["prior"].astype(np.float32)
    x = maps["refine_in"].astype(np.float16) if refine_inputs else None
    return CachedScene(kind, name, cues, pred.disparity.astype(np.float32), gt.astype(np.float32),
                       {"max_disp": pred.meta.get("max_disp")}, d0, refine_in=x)


def _params(raw_mog: torch.Tensor, gamma: torch.Tensor, K: int, alpha_min: float) -> mogel.MoGParams:  # noqa: N803
    """Head output [N,4K,H,W] + gamma [N,1,H,W] -> activated parameters [N,H,W,...] (alpha floor applied)."""
    if alpha_min != 1.0:
        raw_mog = torch.cat([raw_mog[:, : 2 * K], mogel.alpha_floor_raw(raw_mog[:, 2 * K : 3 * K], alpha_min),
                             raw_mog[:, 3 * K :]], 1)
    return mogel.activate(torch.cat([gamma, raw_mog], 1).permute(0, 2, 3, 1), K)


def _crop(s: CachedScene, rng: np.random.Generator, ch: int, cw: int, alt: str = "kept") -> tuple[np.ndarray, ...]:
    """A random crop (cues, gamma, GT, d0) of a cached scene, preferring crops with GT."""
    _, h, w = s.cues.shape
    ch, cw = min(ch, h), min(cw, w)
    y, x = crop_origin(np.isfinite(s.gt), ch, cw, rng)
    sl = (slice(y, y + ch), slice(x, x + cw))
    return s.cues[(slice(None), *sl)], s.gamma[sl], s.gt[sl], alt_of(s, alt)[sl]


def alt_of(s: CachedScene, alt: str = "kept") -> np.ndarray:
    """The blend's other end for a cached scene, float32 [H,W] (HybridConfig.cue_alt): "kept", SGBM's kept
    matches devkit-filled (stereo_unc.models.hybrid.kept_prior_fill of d0 and the validity cue; gamma without
    d0); "comparator", the comparator's disparity (:func:`add_comparator`)."""
    if alt == "comparator":
        if s.comp is None:
            raise ValueError(f"{s.kind}/{s.name}: no comparator disparity cached (cue_fit.add_comparator)")
        return s.comp
    if s.d0 is None:
        return s.gamma
    if s.alt is None:
        v = torch.from_numpy((s.cues[CUE_VALID] > 0.5).astype(np.float32))[None, None]
        s.alt = kept_prior_fill(torch.from_numpy(s.d0)[None, None], v)[0, 0].numpy()
    return s.alt


def head_outputs(head: CueHead, cues: torch.Tensor, gamma: torch.Tensor, alt: torch.Tensor, K: int,  # noqa: N803
                 alpha_min: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The head on cue maps [1,C,H,W]: raw MoG-EL parameters [4K,H,W] (alpha floor not yet applied) and the final
    disparity [H,W] (gamma, or with a blend output alt + w (gamma - alt), as HybridStereo computes it)."""
    raw = head(cues)[0]
    if head.blend:
        return raw[: 4 * K], blend_disparity(alt, gamma, raw[4 * K])
    return raw, gamma


def predict_head(head: CueHead, s: CachedScene, K: int, alpha_min: float,  # noqa: N803
                 scale: float = 1.0, alt: str = "kept") -> tuple[mogel.MoGParams, np.ndarray]:
    """The head's parameters ([1,H,W,...], scaled by ``scale``: calibration) and final disparity on a scene."""
    with torch.no_grad():
        raw, disp = head_outputs(head, torch.from_numpy(s.cues.astype(np.float32))[None], torch.from_numpy(s.gamma),
                                 torch.from_numpy(alt_of(s, alt)), K, alpha_min)
        p = _params(raw[None], disp[None, None], K, alpha_min)
    return mogel.rescale(p, scale), disp.numpy()


def score(head: CueHead, scenes: Sequence[CachedScene], K: int, alpha_min: float,  # noqa: N803
          scale: float = 1.0, alt: str = "kept") -> dict[str, Any]:
    """Ranking metrics of the head's total variance per scene and their means per dataset kind."""
    from stereo_unc.evaluation.uncertainty_metrics import summarise_uncertainty

    per: list[dict[str, Any]] = []
    for s in scenes:
        params, disp = predict_head(head, s, K, alpha_min, scale, alt)
        m = mogel.moments(params)
        tot = (m.aleatoric + m.epistemic)[0].numpy().astype(np.float64)
        ok = np.isfinite(s.gt) & np.isfinite(tot)
        err = np.abs(disp[ok].astype(np.float64) - s.gt[ok])
        err0 = np.abs(s.gamma[ok].astype(np.float64) - s.gt[ok])
        err_alt = np.abs(alt_of(s, alt)[ok].astype(np.float64) - s.gt[ok])
        u = summarise_uncertainty(err, tot[ok])
        per.append({"kind": s.kind, "name": s.name, "spearman": u["spearman"], "ause_epe": u["ause_epe"],
                    "epe": float(err.mean()), "epe_gamma": float(err0.mean()), "epe_alt": float(err_alt.mean())})
    means = {}
    for kind in sorted({p["kind"] for p in per}):
        rows = [p for p in per if p["kind"] == kind]
        means[kind] = {k: float(np.mean([r[k] for r in rows])) for k in ("spearman", "ause_epe", "epe", "epe_gamma")}
    # selection (fixed before the real-data runs): per dataset kind, Spearman minus the EPE relative to SGBM's
    # kept matches devkit-filled (the blend's other end), then the mean over kinds
    for kind, m in means.items():
        rows = [p for p in per if p["kind"] == kind]
        m["epe_alt"] = float(np.mean([r["epe_alt"] for r in rows]))
        m["score"] = m["spearman"] - m["epe"] / m["epe_alt"]
    sel = float(np.mean([v["score"] for v in means.values()])) if means else float("nan")
    return {"per_scene": per, "mean": means, "selection": sel}


def fit(train: Sequence[CachedScene], val: Sequence[CachedScene], cfg: FitConfig,
        log: Callable[[str], None] = print,
        init: dict[str, torch.Tensor] | None = None,
        teacher: CueHead | None = None) -> tuple[CueHead, dict[str, Any]]:
    """Train a head (from ``init``, a head's state dict, when given); returns the best head on the validation
    scenes (the starting head counts as step 0) and the history.

    With a ``teacher`` (a frozen blending head, e.g. the shipped one's) the disparity is the teacher's: the
    MoG-EL loss is taken around the teacher's final disparity, and the new head's blend output only learns to
    copy it (``w_teach`` x smooth-L1 between the two final disparities, no GT term), so the uncertainty is refit
    while the answer stays where the teacher put it."""
    if teacher is not None and not (cfg.blend and teacher.blend):
        raise ValueError("a teacher needs blending heads (blend = True) on both sides")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    cin = int(train[0].cues.shape[0])
    head = CueHead(cin, cfg.K, cfg.width, blend=cfg.blend)
    if init is not None:
        head.load_state_dict(init)
    opt = torch.optim.Adam(head.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    kinds = sorted({s.kind for s in train})
    # per kind: clean scenes and corrupted copies (names with "@") are drawn half and half when both exist
    by_kind = {k: [p for p in ([s for s in train if s.kind == k and "@" not in s.name],
                               [s for s in train if s.kind == k and "@" in s.name]) if p] for k in kinds}
    best: tuple[float, dict[str, torch.Tensor], int] | None = None
    hist: list[dict[str, Any]] = []
    if init is not None and val:
        sc0 = score(head, val, cfg.K, cfg.alpha_min, alt=cfg.alt)
        hist.append({"step": 0, "val": sc0["mean"], "selection": sc0["selection"]})
        log(json.dumps(hist[-1]))
        best = (sc0["selection"], {k: v.clone() for k, v in head.state_dict().items()}, 0)
    t0 = time.perf_counter()
    for step in range(1, cfg.steps + 1):
        opt.zero_grad()
        total = torch.zeros(())
        for b in range(cfg.batch):
            pools = by_kind[kinds[(step * cfg.batch + b) % len(kinds)]]  # datasets alternate: equal weight
            pool = pools[int(rng.integers(len(pools)))]
            s = pool[int(rng.integers(len(pool)))]
            c, g, y, d0 = _crop(s, rng, cfg.crop_h, cfg.crop_w, cfg.alt)
            known = np.flatnonzero(np.isfinite(y).ravel())
            if known.size > cfg.max_pixels:  # the loss on a random subset of the GT pixels
                known = rng.choice(known, cfg.max_pixels, replace=False)
            ys, xs = np.divmod(known, y.shape[1])
            pts = (torch.from_numpy(c.astype(np.float32))[None], torch.from_numpy(ys), torch.from_numpy(xs))
            out = head.at_points(*pts)  # [C_out, n]
            g_k = torch.from_numpy(g.ravel()[known])
            raw_k = out[: 4 * cfg.K]
            a_k = torch.from_numpy(d0.ravel()[known])
            d_k = blend_disparity(a_k, g_k, out[4 * cfg.K]) if head.blend else g_k
            yt = torch.from_numpy(y.ravel()[known])
            if teacher is None:
                p = _params(raw_k.T[:, :, None, None], d_k[:, None, None, None], cfg.K, cfg.alpha_min)
                loss = mogel.loss(p, yt[:, None, None], None, cfg.lam)
                if head.blend:
                    loss = loss + cfg.w_l1 * torch.nn.functional.smooth_l1_loss(d_k, yt)
            else:
                with torch.no_grad():
                    d_t = blend_disparity(a_k, g_k, teacher.at_points(*pts)[-1])
                p = _params(raw_k.T[:, :, None, None], d_t[:, None, None, None], cfg.K, cfg.alpha_min)
                loss = (mogel.loss(p, yt[:, None, None], None, cfg.lam)
                        + cfg.w_teach * torch.nn.functional.smooth_l1_loss(d_k, d_t))
            total = total + loss / cfg.batch
        total.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), 5.0)
        opt.step()
        sched.step()
        if step % cfg.val_every == 0 or step == cfg.steps:
            sc = score(head, val, cfg.K, cfg.alpha_min, alt=cfg.alt) if val else {"selection": float("nan"), "mean": {}}
            rec = {"step": step, "loss": float(total.detach()), "val": sc["mean"], "selection": sc["selection"],
                   "minutes": round((time.perf_counter() - t0) / 60, 2)}
            hist.append(rec)
            log(json.dumps(rec))
            if best is None or sc["selection"] > best[0]:
                best = (sc["selection"], {k: v.clone() for k, v in head.state_dict().items()}, step)
    assert best is not None
    head.load_state_dict(best[1])
    return head, {"history": hist, "best_step": best[2], "best_selection": best[0]}


def calibrate(head: CueHead, scenes: Sequence[CachedScene], K: int, alpha_min: float,  # noqa: N803
              max_pixels: int = 60_000, seed: int = 0, alt: str = "kept") -> Any:
    """Fit the predictive scale on ``scenes`` (a random subset of at most ``max_pixels`` GT pixels)."""
    from stereo_unc.calibration import fit_scale

    fields = ("logits", "p", "gamma", "nu", "alpha", "beta")
    parts: dict[str, list[torch.Tensor]] = {f: [] for f in fields}
    ys = []
    for s in scenes:
        p, _ = predict_head(head, s, K, alpha_min, alt=alt)
        ok = torch.from_numpy(np.isfinite(s.gt))
        for f in fields:
            parts[f].append(getattr(p, f)[0][ok])
        ys.append(torch.from_numpy(s.gt)[ok])
    y = torch.cat(ys)
    idx = torch.from_numpy(np.random.default_rng(seed).permutation(len(y))[:max_pixels])
    flat = mogel.MoGParams(**{f: torch.cat(parts[f])[idx] for f in fields})
    return fit_scale(flat, y[idx])


def export(source: str, head: CueHead, out: str | Path, scale: float, meta: dict[str, Any],
           alt: str = "kept") -> str:
    """Weights = the source model + ``head`` as its cue head, calibration ``scale``; returns the sha256."""
    from stereo_unc.io.checkpoint import FORMAT
    from stereo_unc.weights import sha256_file

    model, cfg = cue_model(source, width=head.width, blend=head.blend, alt=alt)
    if head.net[-1].out_channels != 4 * int(cfg["K"]) + (1 if head.blend else 0):
        raise ValueError("the head's K differs from the source model's")
    model.cue.load_state_dict(head.state_dict())
    cfg = {**cfg, "calibration_scale": float(scale)}
    from stereo_unc.io.checkpoint import save_atomic

    slim = {"format": FORMAT, "model_name": "hybrid-sgbm", "model_config": cfg, "state_dict": model.state_dict(),
            "step": None, "meta": meta}
    save_atomic(slim, out)
    return sha256_file(Path(out))




def save_cached(s: CachedScene, path: str | Path) -> None:
    """Write a cached scene (npz, written to a temporary name then renamed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.part.npz")
    extra = {k: v for k, v in (("d0", s.d0), ("comp", s.comp), ("refine_in", s.refine_in)) if v is not None}
    np.savez(tmp, cues=s.cues, gamma=s.gamma, gt=s.gt, kind=s.kind, name=s.name, meta=json.dumps(s.meta), **extra)
    tmp.replace(path)


def load_cached(path: str | Path) -> CachedScene:
    """Read a scene written by :func:`save_cached`."""
    z = np.load(path)
    return CachedScene(str(z["kind"]), str(z["name"]), z["cues"], z["gamma"], z["gt"], json.loads(str(z["meta"])),
                       z["d0"] if "d0" in z.files else None, comp=z["comp"] if "comp" in z.files else None,
                       refine_in=z["refine_in"] if "refine_in" in z.files else None)


def cache_range(kind: str, spec: str | None) -> int | None:
    """The range a cached scene is made at, as the benchmarks score it: KITTI at 192 px, Middlebury and rescaled
    copies (``scale:F``) with the automatic range pass."""
    from stereo_unc.training.realdev import SCALE_SPEC

    return 192 if kind == "kitti" and not (spec or "").startswith(SCALE_SPEC + ":") else None


def build_cache(root: str | Path, out_dir: str | Path, source: str = SOURCE,
                corruptions: Sequence[str] = (), threads: int | None = None,
                log: Callable[[str], None] = print, folds: int = 1, fold: int = -1) -> list[Path]:
    """Cache every real-dev scene (train and val; ``corruptions``: also copies of the training scenes, specs of
    stereo_unc.classical.corrupt or ``scale:F``, rescaled by stereo_unc.training.realdev.rescale, each with the
    automatic range) under ``out_dir``; existing files are kept (resumable).
    With ``fold = k >= 0``: only the training scenes of cross-fitting fold k (stereo_unc.training.realdev.fold_of)
    and their corrupted copies, no validation scene - the out-of-fold part of a cache whose ``source`` was trained
    with ``data.holdout_fold = k``."""
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.realdev import split, split_fold
    from stereo_unc.weights import LoadedWeights

    if threads:
        torch.set_num_threads(threads)
    model, _ = cue_model(source)
    pr = Predictor(loaded=LoadedWeights(model, "cue-cache", "", source))
    parts = split(root)
    if fold >= 0:
        parts = {"train": split_fold(parts["train"], folds, fold, "--fold")[1], "val": []}
    jobs: list[tuple[str, Any, str | None]] = [(sub, s, None) for sub in ("train", "val") for s in parts[sub]]
    jobs += [("train", s, c) for c in corruptions for s in parts["train"]]
    paths = []
    for sub, sc, corr in jobs:
        path = cached_copy_path(Path(out_dir) / sub, sc, corr)
        paths.append(path)
        cache_copy(pr, sc, corr, path, log, meta={"fold": [fold, folds]} if fold >= 0 else None)
    return paths


def cached_copy_path(folder: Path, scene: Any, corr: str | None) -> Path:
    """Where a real-dev scene, or its ``corr`` copy, is cached: ``folder/KIND-NAME[@SPEC].npz``."""
    return folder / f"{scene.kind}-{scene.name}{_copy_tag(corr)}.npz"


def _copy_tag(corr: str | None) -> str:
    """A cached copy's name suffix: ``@dark-3`` for ``dark:3``, none for the scene as given."""
    return "" if corr is None else "@" + corr.replace(":", "-")


def cache_copy(predictor: Any, scene: Any, corr: str | None, path: Path, log: Callable[[str], None] = print,
               refine_inputs: bool = False, meta: dict[str, Any] | None = None) -> None:
    """Cache a real-dev scene (as given, or its ``corr`` copy, stereo_unc.training.realdev.copy_of) at the range
    the benchmarks score it at (:func:`cache_range`) to ``path`` with :func:`cache_scene`, unless ``path`` exists
    (resumable); ``meta``: more entries for the cached scene's meta."""
    from stereo_unc.training.realdev import copy_of

    if path.is_file():
        return
    t = time.perf_counter()
    left, right, gt = copy_of(scene, corr)
    c = cache_scene(predictor, left, right, gt, cache_range(scene.kind, corr), scene.kind,
                    scene.name + _copy_tag(corr), refine_inputs=refine_inputs)
    c.meta.update({"corrupt": corr, **(meta or {})})
    save_cached(c, path)
    log(f"cached {path} in {time.perf_counter() - t:.1f} s")


def _cached_pair(s: CachedScene, root: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The (possibly corrupted or rescaled) pair a cached scene was made from."""
    from stereo_unc.training.realdev import copy_of, scenes

    base = s.name.partition("@")[0]
    sc = next(x for x in scenes(root) if x.kind == s.kind and x.name == base)
    left, right, _ = copy_of(sc, s.meta.get("corrupt"))
    return left, right


def add_prior(path: str | Path, root: str | Path, source: str = SOURCE) -> bool:
    """Fill in the SGBM prior d0 of a scene cached without it (recomputed from the same, possibly corrupted,
    pair at the cached range); returns whether the file changed."""
    from stereo_unc.models.hybrid import classical_prior
    from stereo_unc.weights import load_weights

    s = load_cached(path)
    if s.d0 is not None:
        return False
    left, right = _cached_pair(s, root)
    cfg = load_weights(source).model.cfg
    s.d0 = classical_prior(cfg, left, right, int(round(s.meta["max_disp"]))).disparity.astype(np.float32)
    save_cached(s, path)
    return True


def add_comparator(path: str | Path, root: str | Path) -> bool:
    """Fill in the comparator's disparity of a cached scene (HybridConfig.cue_alt "comparator"): SGBM on the
    same, possibly corrupted, pair as given (no gain, no padding) at its own range (KITTI 192 px, as the cache
    and the benchmarks use; Middlebury the range pass), devkit-filled, as ``--weights sgbm`` predicts it;
    returns whether the file changed."""
    from stereo_unc.classical.range import search_range
    from stereo_unc.classical.sgbm import sgbm

    s = load_cached(path)
    if s.comp is not None:
        return False
    left, right = _cached_pair(s, root)
    md = search_range(left, right, cache_range(s.kind, s.meta.get("corrupt")), 1.0, {})
    s.comp = sgbm(left, right, md).disparity.astype(np.float32)
    save_cached(s, path)
    return True


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m stereo_unc.training.cue_fit cache|fit|export ...`` (the real-data recipe, see README)."""
    import argparse
    import glob

    ap = argparse.ArgumentParser(prog="python -m stereo_unc.training.cue_fit", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cache", help="cache cue maps of every real-dev scene (resumable)")
    c.add_argument("--root", required=True)
    c.add_argument("--out", required=True)
    c.add_argument("--corrupt", default="",
                   help="also copies of the training scenes: corrupted (dark:3,noise:3) or rescaled (scale:0.5)")
    c.add_argument("--threads", type=int, default=1)
    c.add_argument("--source", default=SOURCE, help="the frozen model (weights name or path)")
    c.add_argument("--folds", type=int, default=1, help="cross-fitting folds of the train split")
    c.add_argument("--fold", type=int, default=-1,
                   help="only this fold's train scenes (out of fold for a source trained without it)")
    f = sub.add_parser("fit", help="train a head on the cached train split, select on val")
    f.add_argument("--cache", required=True)
    f.add_argument("--root", required=True, help="real-dev root (to fill in missing priors)")
    f.add_argument("--out", required=True)
    f.add_argument("--K", type=int, default=20)
    f.add_argument("--steps", type=int, default=1500)
    f.add_argument("--blend", action="store_true")
    f.add_argument("--with-corrupted", action="store_true", help="train on the corrupted copies too")
    f.add_argument("--only-corrupt", default="", help="with --with-corrupted: only these copies, e.g. dark-3,noise-3")
    f.add_argument("--alt", default="kept", choices=("kept", "comparator"), help="the blend's other end")
    f.add_argument("--init-from", default=None, help="start from the cue head of these weights (name or path)")
    f.add_argument("--teacher", default=None,
                   help="keep the final disparity of the cue head of these weights (name or path): refit the "
                        "uncertainty only")
    f.add_argument("--lr", type=float, default=FitConfig.lr)
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--threads", type=int, default=1)
    e = sub.add_parser("export", help="calibrate on the clean train scenes and write weights")
    e.add_argument("--cache", required=True)
    e.add_argument("--head", required=True)
    e.add_argument("--out", required=True)
    e.add_argument("--source", default=SOURCE, help="the frozen model the cache was made with (name or path)")
    a = ap.parse_args(argv)
    if a.cmd == "cache":
        corr = [x for x in a.corrupt.split(",") if x]
        from stereo_unc.errors import StereoUncError

        try:
            build_cache(a.root, a.out, source=a.source, corruptions=corr, threads=a.threads, folds=a.folds,
                        fold=a.fold)
        except StereoUncError as e:
            raise SystemExit(f"error: {e}") from None
        return
    torch.set_num_threads(getattr(a, "threads", 1) or 1)
    if a.cmd == "fit":
        paths = sorted(glob.glob(f"{a.cache}/train/*.npz"))
        only = {x for x in a.only_corrupt.split(",") if x}
        paths = [p for p in paths if "@" not in Path(p).name
                 or (a.with_corrupted and (not only or Path(p).stem.partition("@")[2] in only))]
        val_paths = sorted(glob.glob(f"{a.cache}/val/*.npz"))
        for p in paths:
            add_prior(p, a.root)
            if a.alt == "comparator":
                add_comparator(p, a.root)
        if a.alt == "comparator":
            for p in val_paths:
                add_comparator(p, a.root)
        train = [load_cached(p) for p in paths]
        val = [load_cached(p) for p in val_paths]
        cfg = FitConfig(K=a.K, steps=a.steps, blend=a.blend, seed=a.seed, alt=a.alt, lr=a.lr)
        from stereo_unc.weights import load_weights

        init = load_weights(a.init_from).model.cue.state_dict() if a.init_from else None
        teacher = None
        if a.teacher:
            teacher = load_weights(a.teacher).model.cue.eval()
            for q in teacher.parameters():
                q.requires_grad_(False)
        head, info = fit(train, val, cfg, log=lambda m: print(m, flush=True), init=init, teacher=teacher)
        from stereo_unc.io.checkpoint import save_atomic

        save_atomic({"state": head.state_dict(), "cfg": dict(cfg.__dict__), "info": json.dumps(info),
                     "teacher": a.teacher,
                     "train": [s.name for s in train], "val": [s.name for s in val]}, a.out)
        print(json.dumps(score(head, val, cfg.K, cfg.alpha_min, alt=cfg.alt)["mean"]))
        return
    obj = torch.load(a.head, map_location="cpu", weights_only=True)
    cfg = FitConfig(**obj["cfg"])
    head = CueHead(int(obj["state"]["l1.0.weight"].shape[1]), cfg.K, cfg.width, blend=cfg.blend)
    head.load_state_dict(obj["state"])
    clean = [load_cached(p) for p in sorted(glob.glob(f"{a.cache}/train/*.npz")) if "@" not in Path(p).name]
    cal = calibrate(head, clean, cfg.K, cfg.alpha_min, alt=cfg.alt)
    val = [load_cached(p) for p in sorted(glob.glob(f"{a.cache}/val/*.npz"))]
    meta = {"recipe": "stereo_unc.training.cue_fit", "train_scenes": obj["train"], "val_scenes": obj["val"],
            "calibration": cal.to_dict(), "fit": obj["cfg"]}
    meta["source"] = a.source
    digest = export(a.source, head, a.out, cal.scale, meta, alt=cfg.alt)
    print(json.dumps({"sha256": digest, "calibration": cal.to_dict(),
                      "val": score(head, val, cfg.K, cfg.alpha_min, cal.scale, cfg.alt)["mean"]}))


if __name__ == "__main__":
    main()
