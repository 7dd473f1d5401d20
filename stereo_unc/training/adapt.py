"""``stereo-unc adapt``: refit the base model on a user's own pairs, with GT or without
(stereo_unc.training.adapt_selfsup).

What is fitted, with GT: first the refinement U-Net (stereo_unc.training.adapt_refine: gamma itself, on
``refine_share`` of the time caching left; only when there are selection pairs to judge it), then the
classical-cue head of the base weights (stereo_unc.models.cues.CueHead, 34.6 k parameters in the default: the
per-pixel blend between the refinement's answer and SGBM's kept matches, and the MoG-EL uncertainty), then the
calibration ``scale * V^power`` with its tail factor (stereo_unc.calibration.fit_scale_power). Without GT only the
cue head. The uncertainty branch stays frozen. One pass of the model per pair is cached
(stereo_unc.training.cue_fit.cache_scene, with the refinement's input maps when it is fine-tuned; a second pass
with the fine-tuned refinement when a step of it was kept) and each stage trains on crops of the cache.

The split is fixed before anything is scored: the pairs in the layout's order, every ``val_every``-th held out
(index % val_every == val_every - 1), or the named pairs of ``val``. Held-out pairs are read only by the final
report. Of the remaining pairs every 4th (when there are at least 4) is a selection pair: the fit starts from the
base head (step 0 is a candidate), the best step on the selection pairs (Spearman(total, |err|) minus EPE / EPE of
SGBM's kept matches, stereo_unc.training.cue_fit.score) among the steps whose EPE there is at most ``select_tol``
above the starting head's and whose score beats the starting head's by ``select_min_gain`` is kept, and the
calibration is fitted on the selection pairs (on the fit pairs when there are none), whose errors the head did not
train on.

The report runs the base weights and the adapted weights through the full predictor (photometric steps, range,
calibration, variance bound) on the held-out pairs and scores them with stereo_unc.evaluation (KITTI-style
definitions, pooled, as ``eval`` does for generic folders; plus the means over pairs). The adapted weights are
written only when they are not worse than the base on the held-out pairs (pooled EPE and bad-3).

State lives beside the output (``OUT.adapt/``): the per-pair caches, the plan and the fits' checkpoints, so an
interrupted run resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stereo_unc import mogel
from stereo_unc.errors import DatasetError, OptionError, OutputExistsError, WeightsError
from stereo_unc.training.resumable import Log, Progress

#: the pairs needed: two to fit, one held out
MIN_PAIRS = 3
#: within the fitting pairs, every SELECT_EVERY-th is a selection pair (when there are at least SELECT_EVERY)
SELECT_EVERY = 4
#: the fit's least budget when caching used up --minutes (caching always finishes: every step needs it)
MIN_FIT_SECONDS = 10.0
#: label of the user's pairs in the fitting code (one kind of scene)
KIND = "user"
#: the summary metrics of a report row, in table order
ROW_KEYS = ("EPE", "bad-1", "bad-2", "bad-3", "D1", "EPE_mean", "bad-3_mean", "spearman", "ause_epe", "cov68",
            "cov95")


@dataclass(frozen=True)
class AdaptConfig:
    """Settings of one adaptation (defaults: the command line's)."""

    minutes: float = 20.0  # wall-clock budget of caching + fitting (the fit gets what caching left, >= 10 s)
    seed: int = 0
    val_every: int = 4
    val: tuple[str, ...] = ()
    base: str = "default"
    max_steps: int = 4000
    batch: int = 4
    crop_h: int = 192
    crop_w: int = 320
    lr: float = 1e-3
    lam: float = 0.05
    w_l1: float = 0.5
    max_pixels: int = 8192
    select_every_steps: int = 100
    #: a step is eligible only when its EPE on the selection pairs is at most (1 + select_tol) times the starting
    #: head's (after a refinement stage the starting head's uncertainty was fitted to another gamma: refitting it
    #: may move the blend by a few hundredths of a pixel)
    select_rule: str = "epe-within-tol-min-gain"
    select_tol: float = 0.005
    #: and only when its selection score beats the starting head's by at least this (a smaller gain is within what
    #: a few selection pairs can tell apart)
    select_min_gain: float = 0.01
    checkpoint_seconds: float = 60.0
    threads: int = 1
    #: "auto": with GT when every pair has it, without when none has; "off": never read GT (self-supervised,
    #: stereo_unc.training.adapt_selfsup); "on": every pair must have GT
    gt: str = "auto"
    #: without GT: weight of the distillation of the MoG-EL outputs, and of the blend logit, to the base head's
    w_unc: float = 1.0
    w_logit: float = 0.01
    #: with GT: fine-tune the refinement U-Net first (stereo_unc.training.adapt_refine) on this share of the time
    #: caching left; the cue head gets the rest
    refine: bool = True
    refine_share: float = 0.5
    refine_lr: float = 1e-4
    refine_ema: float = 0.995
    #: with GT, after a refinement stage that kept a step: weight of the MSE of the cue head's blend logit to the
    #: starting head's, so that only its uncertainty is refitted to the new refinement (0: the blend is refitted
    #: too; docs/adapt.md, step 4, has the measurements behind it)
    hold_blend: float = 1.0


@dataclass
class Split:
    """Indices into the pair list: ``fit`` (the head trains on them), ``select`` (step choice and calibration),
    ``held`` (the report only)."""

    fit: list[int]
    select: list[int]
    held: list[int]
    rule: str = ""

    def to_dict(self, names: Sequence[str]) -> dict[str, Any]:
        return {"rule": self.rule, **{k: [names[i] for i in getattr(self, k)] for k in ("fit", "select", "held")}}


@dataclass
class AdaptResult:
    """What :func:`adapt` did: the report (base vs adapted on the held-out pairs), whether the adapted weights were
    written, where, and their sha256."""

    report: dict[str, Any]
    written: bool
    out: Path
    record: Path | None = None
    sha256: str = ""
    info: dict[str, Any] = field(default_factory=dict)


def split_pairs(names: Sequence[str], val_every: int = 4, val: Sequence[str] = ()) -> Split:
    """The fixed split of :mod:`this module <stereo_unc.training.adapt>` (docstring); too few pairs is a
    DatasetError, an unknown ``val`` name or ``val_every < 2`` an OptionError."""
    n = len(names)
    if n < MIN_PAIRS:
        raise DatasetError(f"adapt needs at least {MIN_PAIRS} pairs (2 to fit, 1 held out), found {n}")
    if val:
        unknown = [v for v in val if v not in names]
        if unknown:
            raise OptionError(f"--val names pairs that are not in the dataset: {', '.join(unknown[:5])}")
        held = [i for i, nm in enumerate(names) if nm in set(val)]
        rule = f"held out: the {len(held)} pairs named by --val"
    else:
        if val_every < 2:
            raise OptionError(f"--val-every must be >= 2, got {val_every}")
        held = [i for i in range(n) if i % val_every == val_every - 1]
        rule = f"held out: every {val_every}th pair in the layout's order (index % {val_every} == {val_every - 1})"
    rest = [i for i in range(n) if i not in set(held)]
    if len(rest) < 2 or not held:
        raise DatasetError(f"adapt needs at least 2 pairs to fit and 1 held out; the split gives {len(rest)} and "
                           f"{len(held)} of {n} pairs")
    select = [i for j, i in enumerate(rest) if j % SELECT_EVERY == SELECT_EVERY - 1] if len(rest) >= SELECT_EVERY \
        else []
    fit = [i for i in rest if i not in set(select)]
    rule += f"; of the others every {SELECT_EVERY}th selects the step and fits the calibration"
    return Split(fit, select, held, rule)


def uses_gt(samples: Sequence[Any], gt: str = "auto") -> bool:
    """Whether :func:`adapt` fits with GT (AdaptConfig.gt): "on" needs GT for every pair, "off" reads none, "auto"
    takes GT when every pair has it and none when no pair has; refuses (one line) a bad value or a mix."""
    if gt not in ("auto", "on", "off"):
        raise OptionError(f"--gt-mode must be auto, on or off, got {gt!r}")
    if gt == "off":
        return False
    missing = [s.name for s in samples if not s.has("gt")]
    if not missing:
        return True
    if gt == "auto" and len(missing) == len(samples):
        return False
    raise DatasetError(f"{len(missing)} of {len(samples)} pair(s) have no GT ({', '.join(missing[:3])}): give GT "
                       "for every pair, or adapt without reading it (--no-gt)")


def existing_outputs(out: Path) -> list[Path]:
    """The files :func:`adapt` writes for ``out`` that exist already: the weights, their record and their lite
    graphs (stereo_unc.lite.export.write_graphs names them; with a refinement ensemble also its members')."""
    import glob

    from stereo_unc.lite.graphs import GRAPHS

    files = [out, record_path(out), *(out.with_name(f"{out.stem}.{g}.onnx") for g in GRAPHS),
             *sorted(out.parent.glob(f"{glob.escape(out.stem)}.member*.onnx"))]  # a refinement ensemble's graphs
    return [p for p in files if p.exists()]


def state_dir(out: str | Path) -> Path:
    """Where an adaptation to ``out`` keeps its caches and checkpoint: ``OUT.adapt/`` beside it."""
    out = Path(out)
    return out.with_name(out.name + ".adapt")


def record_path(out: str | Path) -> Path:
    """The record written beside the weights (stereo_unc.record_sidecar.sidecar_path)."""
    from stereo_unc.record_sidecar import sidecar_path

    return sidecar_path(Path(out))


# ------------------------------------------------------------------------------------------- the base model


def base_model(spec: str) -> tuple[Any, Any]:
    """(loaded base weights, their model) after checking the model has a blending cue head whose other end is
    SGBM's kept matches (what :func:`adapt` refits)."""
    from stereo_unc.weights import load_weights

    lw = load_weights(spec)
    m = lw.model
    cfg = getattr(m, "cfg", None)
    if m is None or getattr(m, "cue", None) is None or not getattr(cfg, "cue_blend", False):
        raise WeightsError(f"adapt needs base weights with a blending cue head (the default has one); {spec!r} "
                           "has none")
    if getattr(cfg, "cue_alt", "kept") != "kept":
        raise WeightsError(f"adapt refits cue heads that blend with SGBM's kept matches; {spec!r} blends with "
                           f"{cfg.cue_alt!r}")
    return lw, m


def unblended(model: Any) -> Any:
    """A copy of ``model`` whose cue head's blend is not applied, so a prediction's disparity is the refinement's
    gamma (what the head's cache needs, stereo_unc.training.cue_fit.cache_scene), without a refinement ensemble."""
    import copy

    m = copy.deepcopy(model)
    m.cfg = replace(m.cfg, cue_blend=False, members=0)  # the cache needs gamma, not the ensemble's split
    m.members = None
    return m.eval()


def _kind_of(sample: Any, key: str) -> str:
    return str(sample.meta.get("dataset") or key)


def _max_disp(sample: Any, key: str) -> int | None:
    from stereo_unc.evaluation.dataset_spec import default_max_disp

    return default_max_disp(_kind_of(sample, key), sample)[0]


# ------------------------------------------------------------------------------------------- caching


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:16]


def cache_pairs(samples: Sequence[Any], idx: Sequence[int], key: str, model: Any, base_sha: str, cache: Path,
                progress: Progress | None = None, log: Log | None = None, use_gt: bool = True,
                refine_inputs: bool = False) -> list[Any]:
    """Cached passes of ``model`` (stereo_unc.training.cue_fit.CachedScene) over the pairs ``idx``; existing
    cache files of the same ``base_sha`` (the weights' digest, with a fine-tuned refinement also its digest) are
    reused (an interrupted run resumes here). ``use_gt`` False: the GT is not read (the cache's GT map is all
    unknown). ``refine_inputs``: also keep the refinement's input maps (stereo_unc.training.adapt_refine)."""
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.cue_fit import cache_scene, load_cached, save_cached
    from stereo_unc.weights import LoadedWeights

    pr = Predictor(loaded=LoadedWeights(unblended(model), "adapt-cache", base_sha, "adapt"))
    out = []
    for n, i in enumerate(idx):
        s = samples[i]
        path = cache / f"{_digest([base_sha, s.name, str(s.left_path), use_gt, refine_inputs])}.npz"
        if path.is_file():
            out.append(load_cached(path))
        else:
            t = time.perf_counter()
            gt = s.gt if use_gt else np.full(s.left.shape[:2], np.inf, np.float32)
            if gt is None:
                raise DatasetError(f"pair {s.name} has no GT: adapt with GT needs GT for every pair it fits on")
            c = cache_scene(pr, s.left, s.right, gt, _max_disp(s, key), KIND, s.name, refine_inputs)
            save_cached(c, path)
            out.append(c)
            if log:
                log(f"cached {s.name} in {time.perf_counter() - t:.1f} s")
        if progress:
            progress("cache", n + 1, len(idx))
    return out


# ------------------------------------------------------------------------------------------- fitting


def _loss(head: Any, s: Any, rng: np.random.Generator, cfg: AdaptConfig, k: int, alpha_min: float,
          teacher: Any = None) -> torch.Tensor:
    """MoG-EL loss (NLL + lam * regulariser) around the blended disparity plus w_l1 * smooth-L1 to GT, on up to
    ``max_pixels`` GT pixels of a random crop of cached scene ``s``; with a ``teacher`` (the starting head, given
    when ``hold_blend`` > 0) also ``hold_blend`` x the MSE of the blend logit to the teacher's."""
    from stereo_unc.models.hybrid import blend_disparity
    from stereo_unc.training.cue_fit import _crop, _params

    c, g, y, d0 = _crop(s, rng, cfg.crop_h, cfg.crop_w)
    known = np.flatnonzero(np.isfinite(y).ravel())
    if known.size == 0:
        return torch.zeros(())
    if known.size > cfg.max_pixels:
        known = rng.choice(known, cfg.max_pixels, replace=False)
    ys, xs = np.divmod(known, y.shape[1])
    pts = (torch.from_numpy(c.astype(np.float32))[None], torch.from_numpy(ys), torch.from_numpy(xs))
    out = head.at_points(*pts)
    d = blend_disparity(torch.from_numpy(d0.ravel()[known]), torch.from_numpy(g.ravel()[known]), out[4 * k])
    yt = torch.from_numpy(y.ravel()[known])
    p = _params(out[: 4 * k].T[:, :, None, None], d[:, None, None, None], k, alpha_min)
    total = mogel.loss(p, yt[:, None, None], None, cfg.lam) + cfg.w_l1 * torch.nn.functional.smooth_l1_loss(d, yt)
    if teacher is not None:
        with torch.no_grad():
            ref = teacher.at_points(*pts)[4 * k]
        total = total + cfg.hold_blend * ((out[4 * k] - ref) ** 2).mean()
    return total


def fit_head(fit: Sequence[Any], select: Sequence[Any], init: dict[str, torch.Tensor], k: int, width: int,
             alpha_min: float, cfg: AdaptConfig, ckpt: Path, plan_id: str, budget_s: float,
             progress: Progress | None = None, log: Log | None = None,
             radius: int | None = None) -> tuple[Any, dict[str, Any]]:
    """Train a blending cue head from ``init`` on crops of the ``fit`` scenes for ``budget_s`` seconds of
    fitting in all or ``max_steps`` (stereo_unc.training.resumable.run_fit: resumable from ``ckpt`` of the same
    plan); returns the best head on the ``select`` scenes (the initial head is step 0; with no selection scenes
    the last step) and the history. ``radius`` (the model's census window, given without GT): the
    self-supervised loss and selection of stereo_unc.training.adapt_selfsup instead of GT's."""
    from stereo_unc.models.cues import CueHead
    from stereo_unc.training.cue_fit import score
    from stereo_unc.training.resumable import run_fit

    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    head = CueHead(int(fit[0].cues.shape[0]), k, width, blend=True)
    head.load_state_dict(init)
    opt = torch.optim.Adam(head.parameters(), lr=cfg.lr)
    selfsup = radius is not None
    teacher = None
    if selfsup or cfg.hold_blend > 0:
        teacher = CueHead(int(fit[0].cues.shape[0]), k, width, blend=True)
        teacher.load_state_dict(init)
        teacher.eval()
    if selfsup:
        from stereo_unc.training import adapt_selfsup as ss

    def one(s: Any) -> torch.Tensor:
        if selfsup:
            return ss.self_loss(head, teacher, s, rng, (cfg.crop_h, cfg.crop_w), cfg.max_pixels, k, int(radius),
                                cfg.w_unc, cfg.w_logit)
        return _loss(head, s, rng, cfg, k, alpha_min, teacher)

    def loss(step: int) -> torch.Tensor:
        return sum(one(fit[int(rng.integers(len(fit)))]) for _ in range(cfg.batch)) / cfg.batch

    def evaluate_select(step: int, hist: list[dict[str, Any]]) -> float:
        """The step's selection score; with GT NaN (never chosen) when its EPE on the selection pairs is more than
        ``select_tol`` above the starting head's (a step may not trade accuracy for ranking) or its score is not at
        least ``select_min_gain`` above the starting head's."""
        if selfsup:
            sc = ss.selection_score(head, select, k, alpha_min, int(radius))
            hist.append({"step": step, "selection": sc["selection"], "census_cost": sc["census_cost"]})
            return float(sc["selection"])
        sc = score(head, select, k, alpha_min)
        m = sc["mean"].get(KIND, {})
        hist.append({"step": step, "selection": sc["selection"], **{x: m.get(x) for x in
                                                                   ("spearman", "ause_epe", "epe", "epe_alt")}})
        if step and hist[-1]["epe"] is not None and (
                hist[-1]["epe"] > hist[0]["epe"] * (1.0 + cfg.select_tol)
                or sc["selection"] < hist[0]["selection"] + cfg.select_min_gain):
            return float("nan")
        return float(sc["selection"])

    run = run_fit(head, opt, rng, loss, evaluate_select if select else None, max_steps=cfg.max_steps,
                  budget_s=budget_s, select_every=cfg.select_every_steps, ckpt=ckpt, plan=plan_id,
                  checkpoint_seconds=cfg.checkpoint_seconds, phase="fit", progress=progress, log=log)
    return head, run.to_dict()


def _refine_stage(model: Any, fit_sc: list[Any], sel_sc: list[Any], samples: Sequence[Any], sp: Split, key: str,
                  base_sha: str, cfg: AdaptConfig, sd: Path, plan_id: str, deadline: float,
                  progress: Progress | None, log: Log | None) -> tuple[list[Any], list[Any], dict[str, Any]]:
    """Fine-tune ``model.refine`` in place on the cached fit pairs (stereo_unc.training.adapt_refine) for
    ``refine_share`` of the time left; when a step beats the base refinement on the selection pairs, cache the
    pairs again with it (the cue head's maps read its answer). Returns the scenes the cue head fits on and the
    stage's history."""
    from stereo_unc.training.adapt_refine import RefineConfig, fit_refine
    from stereo_unc.training.loop import param_digest

    rcfg = RefineConfig(lr=cfg.refine_lr, seed=cfg.seed, checkpoint_seconds=cfg.checkpoint_seconds,
                        ema=cfg.refine_ema)
    budget = max(cfg.refine_share * (deadline - time.time()), MIN_FIT_SECONDS)
    run = fit_refine(model, fit_sc, sel_sc, rcfg, sd / "refine.pt", plan_id, budget, progress, log)
    info = run.to_dict()
    if run.best_step == 0:
        if log:
            log("no refinement step beat the base refinement on the selection pairs: it is kept")
        return [replace(s, refine_in=None) for s in fit_sc], [replace(s, refine_in=None) for s in sel_sc], info
    if log:
        log(f"refinement: step {run.best_step} of {run.steps} kept; caching the pairs again with it")
    tag = f"{base_sha}:refine:{param_digest(model.refine)[:16]}"
    again = cache_pairs(samples, sp.fit + sp.select, key, model, tag, sd / "cache", progress, log, True)
    return again[: len(sp.fit)], again[len(sp.fit):], info


def calibrate(head: Any, scenes: Sequence[Any], k: int, alpha_min: float, seed: int, pixels: int = 60_000) -> Any:
    """``(scale, power, tail)`` of the head's predictive distribution on ``scenes``
    (stereo_unc.calibration.fit_scale_power over the tail grid of stereo_unc.training.real_calibration), from
    about ``pixels`` GT pixels in all (at least 2000 per scene where it has them)."""
    from stereo_unc.calibration import fit_scale_power
    from stereo_unc.training.cue_fit import predict_head
    from stereo_unc.training.real_calibration import _gather, tail_grid

    per = max(min(2000, pixels), pixels // max(len(scenes), 1))
    params, y, kinds, _ = _gather(((KIND, s.name, predict_head(head, s, k, alpha_min)[0], s.gt) for s in scenes),
                                  per, seed)
    return fit_scale_power(params, y, kinds, tails=tail_grid(alpha_min))


def export(model: Any, head: Any, cal: Any, out: Path, meta: dict[str, Any],
           pipeline: dict[str, Any] | None = None, drop_members: bool = False) -> str:
    """The base model with ``head`` as its cue head and the calibration ``cal``, saved to ``out`` (with the base
    record's ``pipeline`` table, so it runs the same steps around the network); returns the sha256.
    ``drop_members``: without the base's refinement ensemble (its members were fitted from the base refinement,
    not from a fine-tuned one), so the adapted model reports MoG-EL's own split."""
    from stereo_unc.io.checkpoint import FORMAT, save_atomic
    from stereo_unc.weights import _build_from_ours, sha256_file

    state = {n: v.clone() for n, v in model.state_dict().items() if not (drop_members and n.startswith("members."))}
    for n, v in head.state_dict().items():
        state["cue." + n] = v.clone()
    cfg = {**model.cfg.to_dict(), **({"members": 0} if drop_members else {}),
           "calibration_scale": float(cal.scale), "calibration_power": float(cal.power),
           "calibration_tail": float(cal.tail),
           "calibration_texture_power": float(getattr(cal, "texture_power", 0.0))}
    obj = {"format": FORMAT, "model_name": "hybrid-sgbm", "model_config": cfg, "state_dict": state, "step": None,
           "meta": meta, **({"pipeline": dict(pipeline)} if pipeline else {})}
    _build_from_ours(obj, str(out))  # must load strictly
    save_atomic(obj, out)
    return sha256_file(out)


# ------------------------------------------------------------------------------------------- report


def score_pairs(predictor: Any, samples: Sequence[Any], key: str, progress: Progress | None = None,
                label: str = "") -> dict[str, Any]:
    """Disparity (stereo_unc.evaluation.evaluate.DisparityScorer, KITTI-style definitions, pooled) and uncertainty
    metrics (uncertainty_for_image / UncertaintyScorer) of ``predictor`` on ``samples``: a summary row
    (:data:`ROW_KEYS`) and per-pair rows."""
    from stereo_unc.evaluation.evaluate import (
        DisparityScorer,
        UncertaintyScorer,
        metric_disparity,
        uncertainty_for_image,
    )

    scorer, unc = DisparityScorer("generic"), UncertaintyScorer()
    per = []
    for n, s in enumerate(samples):
        pred = predictor.predict(s.left, s.right, max_disp=_max_disp(s, key), keep_params=True)
        disp = metric_disparity(pred)
        d = scorer.add(s, disp, s.name)
        u = uncertainty_for_image(disp, s.gt, pred.aleatoric, pred.epistemic, pred.params, curves=False)
        unc.add(u)
        row = {"name": s.name, "EPE": d["all"]["EPE"], "bad-3": d["all"]["bad-3"], "D1": d["all"]["D1-all"],
               "spearman": u.get("total", {}).get("spearman")}
        per.append(row)
        if progress:
            progress("report " + label, n + 1, len(samples))
    agg = scorer.report()["all"]
    ua = unc.report()
    pv = ua.get("predictive", {})
    summary = {"EPE": agg["EPE"], "bad-1": agg["bad-1"], "bad-2": agg["bad-2"], "bad-3": agg["bad-3"],
               "D1": agg["D1-all"], "EPE_mean": float(np.mean([r["EPE"] for r in per])),
               "bad-3_mean": float(np.mean([r["bad-3"] for r in per])),
               "spearman": ua.get("total", {}).get("spearman"), "ause_epe": ua.get("total", {}).get("ause_epe"),
               "cov68": pv.get("coverage@0.68"), "cov95": pv.get("coverage@0.95")}
    return {"summary": summary, "per_pair": per}


def verdict(base: dict[str, Any], adapted: dict[str, Any]) -> tuple[bool, str]:
    """Whether the adapted weights are not worse than the base on the held-out pairs (pooled EPE and bad-3), and
    a sentence saying so."""
    b, a = base["summary"], adapted["summary"]
    ok = a["EPE"] <= b["EPE"] and a["bad-3"] <= b["bad-3"]
    rel = {m: 100.0 * (a[m] - b[m]) / b[m] if b[m] else float("nan") for m in ("EPE", "bad-3")}
    txt = (f"held-out EPE {b['EPE']:.3f} -> {a['EPE']:.3f} px ({rel['EPE']:+.1f} %), bad-3 {b['bad-3']:.2f} -> "
           f"{a['bad-3']:.2f} % ({rel['bad-3']:+.1f} %)")
    same = a["EPE"] == b["EPE"] and a["bad-3"] == b["bad-3"]
    lead = ("the adapted model is not worse than the base (same disparity): " if same else
            "the adapted model is better than the base: " if ok else "the adapted model is WORSE than the base: ")
    return ok, lead + txt


def lite_graphs(out: Path, digest: str, log: Log | None = None) -> dict[str, Any] | None:
    """The lite runtime's graphs of the adapted weights ``out``, exported beside it (stereo_unc.lite.export), as the
    record's ``[lite]`` table; None (said in ``log``) where the ``onnx`` package to export them is not installed,
    and the adapted weights then run the torch runtime."""
    import tomllib

    from stereo_unc.weights import load_weights

    try:
        import onnx  # noqa: F401 - the export needs it
    except ImportError:
        if log:
            log("no lite graphs written (exporting them needs the onnx package: pip install 'stereo-unc[export]'); "
                "the adapted weights run the torch runtime")
        return None
    from stereo_unc.lite.export import write_graphs

    _, table = write_graphs(load_weights(str(out)).model, out, digest)
    return tomllib.loads(table)["lite"]


# ------------------------------------------------------------------------------------------- the whole run


def adapt(samples: Sequence[Any], out: str | Path, cfg: AdaptConfig = AdaptConfig(), key: str = "generic", *,
          overwrite: bool = False, fresh: bool = False, keep_state: bool = False, progress: Progress | None = None,
          log: Log | None = None, source: dict[str, Any] | None = None) -> AdaptResult:
    """Pairs (stereo_unc.data.datasets.Sample, with GT) -> split -> cache -> fit -> calibrate -> report ->
    weights file ``out`` plus its record beside it (when not worse than the base). ``key``: the layout's dataset
    name (ranges as ``eval`` uses them); ``source``: how the pairs were given (kept in the record)."""
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.record_sidecar import adapted_record, write_record

    out = Path(out)
    if out.suffix != ".pt":
        raise OptionError(f"-o must name a .pt weights file, got {out}")
    if (there := existing_outputs(out)) and not overwrite:
        raise OutputExistsError(f"{there[0]} exists (pass --overwrite to replace it)")
    if cfg.minutes <= 0:
        raise OptionError(f"--minutes must be > 0, got {cfg.minutes}")
    t_start = time.time()
    deadline = t_start + 60.0 * cfg.minutes
    names = [s.name for s in samples]
    if len(set(names)) != len(names):
        raise DatasetError("adapt needs distinct pair names; the dataset repeats some")
    sp = split_pairs(names, cfg.val_every, cfg.val)
    use_gt = uses_gt(samples, cfg.gt)
    torch.set_num_threads(cfg.threads)
    import cv2

    cv2.setNumThreads(cfg.threads)
    lw, model = base_model(cfg.base)
    k, width, alpha_min = int(model.cfg.K), int(model.cfg.cue_width), float(model.cfg.alpha_min)
    sd = state_dir(out)
    if fresh and sd.exists():
        shutil.rmtree(sd)
    sd.mkdir(parents=True, exist_ok=True)
    plan = {"base_sha256": lw.sha256, "pairs": names, "split": sp.to_dict(names),
            "fit": {k_: v for k_, v in asdict(cfg).items() if k_ not in ("minutes", "threads", "val")}}
    plan_id = _digest(plan)
    (sd / "plan.json").write_text(json.dumps(plan, indent=1))
    if log:
        log(f"{len(sp.fit)} pairs to fit, {len(sp.select)} to select the step and calibrate, {len(sp.held)} held out")
    if log and not use_gt:
        log("no GT read: the cue head learns from the census cost of the left view against the right one; the "
            "base calibration is kept")
    refine = use_gt and cfg.refine and bool(sp.select)
    if use_gt and cfg.refine and not sp.select and log:
        log(f"no refinement stage: it needs selection pairs (at least {SELECT_EVERY} pairs besides the held-out "
            "ones) to tell whether fine-tuning helped; the cue head alone is refitted")
    cached = cache_pairs(samples, sp.fit + sp.select, key, model, lw.sha256, sd / "cache", progress, log, use_gt,
                         refine_inputs=refine)
    fit_sc, sel_sc = cached[: len(sp.fit)], cached[len(sp.fit):]
    del cached  # with a refinement stage its scenes are replaced below: no second reference keeps them in memory
    refined = None
    if refine:
        fit_sc, sel_sc, refined = _refine_stage(model, fit_sc, sel_sc, samples, sp, key, lw.sha256, cfg, sd,
                                                plan_id, deadline, progress, log)
    tuned = bool(refined and refined["best_step"] > 0)  # a refinement step was kept: the blend is held (hold_blend)
    if tuned and log:
        log("the cue head's blend is held at the base head's; its uncertainty is refitted to the new refinement")
    head, info = fit_head(fit_sc, sel_sc, model.cue.state_dict(), k, width, alpha_min,
                          cfg if tuned else replace(cfg, hold_blend=0.0), sd / "fit.pt", plan_id,
                          max(deadline - time.time(), MIN_FIT_SECONDS), progress, log,
                          radius=None if use_gt else int(model.cfg.radius))
    if use_gt:
        cal = calibrate(head, sel_sc or fit_sc, k, alpha_min, cfg.seed)
    else:
        from stereo_unc.training.adapt_selfsup import kept_calibration

        cal = kept_calibration(model)
    cand = sd / "candidate.pt"
    refine_info = None if refined is None else {x: refined[x] for x in ("steps", "best_step", "fit_minutes")}
    meta = {"adapt": {"base": cfg.base, "base_sha256": lw.sha256, "split": sp.to_dict(names),
                      "calibration": cal.to_dict(), "fit": {**asdict(cfg), **{x: info[x] for x in
                                                                             ("steps", "best_step", "best_selection",
                                                                              "fit_minutes")}},
                      "refine": refine_info}}
    digest = export(model, head, cal, cand, meta, getattr(lw, "pipeline", None),
                    drop_members=tuned)
    held = [samples[i] for i in sp.held]
    if use_gt:
        rep_base = score_pairs(Predictor(cfg.base, threads=cfg.threads), held, key, progress, "base")
        rep_new = score_pairs(Predictor(str(cand), threads=cfg.threads), held, key, progress, "adapted")
        ok, sentence = verdict(rep_base, rep_new)
    else:
        from stereo_unc.training.adapt_selfsup import self_verdict, unsupervised_scores

        rep_base = unsupervised_scores(Predictor(cfg.base, threads=cfg.threads), held,
                                       lambda s: _max_disp(s, key), progress, "base")
        rep_new = unsupervised_scores(Predictor(str(cand), threads=cfg.threads), held,
                                      lambda s: _max_disp(s, key), progress, "adapted")
        ok, sentence = self_verdict(rep_base, rep_new)
    report = {"mode": "gt" if use_gt else "self-supervised", "held_out": [s.name for s in held],
              "base": rep_base, "adapted": rep_new, "better": ok,
              "verdict": sentence, "split": sp.to_dict(names), "calibration": cal.to_dict(),
              "fit": {x: info[x] for x in ("steps", "best_step", "best_selection", "fit_minutes", "history")},
              "refine": refined,
              "base_weights": {"spec": cfg.base, "sha256": lw.sha256}, "seed": cfg.seed,
              "minutes_total": round((time.time() - t_start) / 60, 2), "source": source or {}}
    res = AdaptResult(report, False, out, info={"candidate": str(cand)})
    if not ok:
        return res
    if (there := existing_outputs(out)) and not overwrite:
        raise OutputExistsError(f"{there[0]} appeared while adapting; not replaced (pass --overwrite)")
    cand.replace(out)
    rec = adapted_record(out, digest, lw, model, report)
    lite = lite_graphs(out, digest, log)
    if lite is not None:
        rec["lite"] = lite
    write_record(record_path(out), rec)
    if not keep_state:
        shutil.rmtree(sd, ignore_errors=True)
    return AdaptResult(report, True, out, record_path(out), digest)
