"""``evaluate(data, weights)``: every sample of a :class:`DatasetSpec` through one :class:`Predictor`, then the
benchmark's own disparity metrics and the uncertainty metrics, per image and aggregated.

Disparity metrics (stereo_unc/evaluation/metrics.py, the benchmarks' definitions):

* ``kitti2015`` / ``kitti2012``: the devkit's D1 (|err| > 3 px and > 5 % of GT) on ``all`` (disp_occ) and,
  when every frame has it, ``noc`` (disp_noc) GT, pooled over images after the devkit's background
  filling, with density; D1-bg/fg where obj_map exists; EPE and bad-1/2/3 (bad-3 is not D1).
* ``middlebury2014``: bad 0.5/1/2/4, avgerr, rms, A50/A90/A95/A99 on nonocc and all, per scene and their plain
  mean; predictions clipped to ``[0, ndisp]`` of calib.txt as the SDK does.
* ``middlebury2001`` / ``2003`` / ``2005`` / ``2006``: the same MiddEval3 definitions on ``all`` (known GT; these
  sets ship no occlusion masks and no calib.txt), per scene and their plain mean.
* ``eth3d``: bad-1/2/4, avgerr, rms (and quantiles) on nonocc and all, per scene and their mean.
* ``sceneflow``: EPE (pooled and mean of images), bad-1, bad-3 on ``0 <= gt < 192`` and all pixels.
* ``generic``: KITTI-style definitions (D1 rule, EPE, bad-1/2/3, density), pooled.

A prediction's holes (SGBM's invalid pixels) are kept as holes and scored by the metric code (filled exactly
as the devkit does, density reported), never filled here.

Uncertainty metrics (weights with MoG-EL heads only; skipped with a note otherwise), on pixels with finite GT:

* ranking metrics for ``aleatoric``, ``epistemic`` and ``total`` separately: AUSE / AURG for EPE and for bad-3
  (``steps`` sparsification steps, not normalised), AUC of the bad-3 confidence curve and its optimum
  (Poggi et al.), Spearman's rho between uncertainty and error;
* ``predictive`` (one block, since the predictive distribution does not depend on the uncertainty kind):
  mixture NLL (``mogel.mixture_nll``), coverage and mean width of the central intervals at 50/68/90/95 %
  (``mogel.interval``) and their AUCE, plus a 19-level calibration curve (5 %..95 %) from the PIT
  ``F(gt)`` (``mogel.mixture_cdf``; the mixture is symmetric about gamma, so ``gt`` lies in the central
  ``L`` interval iff ``|2 F(gt) - 1| <= L``).

Aggregation of uncertainty metrics: ``predictive`` values are pooled over pixels (pixel-weighted); ranking
metrics and sparsification curves are the mean of per-image values.
"""

from __future__ import annotations

import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stereo_unc.errors import OptionError, OutputExistsError
from stereo_unc.evaluation.dataset_spec import DatasetSpec, dataset_key, default_max_disp, open_samples

__all__ = [
    "LEVELS",
    "CAL_LEVELS",
    "DEFAULT_STEPS",
    "DatasetSpec",
    "dataset_key",
    "open_samples",
    "default_max_disp",
    "DisparityScorer",
    "UncertaintyScorer",
    "uncertainty_for_image",
    "uncertainty_pixels",
    "metric_disparity",
    "SubmissionWriter",
    "run_label",
    "evaluate",
]

#: Nominal levels of the central predictive intervals whose coverage is reported.
LEVELS: tuple[float, ...] = (0.5, 0.68, 0.9, 0.95)
#: Levels of the calibration curve (from the PIT), 5 % .. 95 %.
CAL_LEVELS: tuple[float, ...] = tuple(round(0.05 * k, 2) for k in range(1, 20))
#: Sparsification steps (removed fractions k / steps, k = 0 .. steps - 1).
DEFAULT_STEPS = 20
KINDS = ("aleatoric", "epistemic", "total")


def metric_disparity(pred: Any) -> np.ndarray:
    """The disparity to score: the prediction with its holes (``pred.valid`` False) as NaN, so the metric code
    fills them exactly as the benchmark does and reports density."""
    d = np.asarray(pred.disparity, dtype=np.float32)
    if getattr(pred, "valid", None) is not None:
        d = np.where(pred.valid, d, np.float32(np.nan)).astype(np.float32)
    return d


# ------------------------------------------------------------------------------------------ disparity metrics


class DisparityScorer:
    """Per-image and aggregate disparity metrics of one dataset, with the benchmark's own aggregation."""

    def __init__(self, key: str, sceneflow_max_disp: float = 192.0) -> None:
        from stereo_unc.evaluation import metrics as M

        self.key = key
        self.notes: list[str] = []
        self.n_scored = 0
        self.n_unscored = 0
        self._kitti_all = M.KittiAccumulator()
        self._kitti_noc = M.KittiAccumulator()
        self._n_noc = 0
        self._mean = M.MeanAccumulator()
        self._sf = M.SceneFlowAccumulator(sceneflow_max_disp)

    def protocol(self) -> list[str]:
        """One line per convention this dataset's numbers follow."""
        k = self.key
        if k in ("kitti2015", "kitti2012"):
            return [
                "KITTI devkit: D1 = |err| > 3 px and > 5 % of GT; pooled over images (sum outliers / sum "
                "GT pixels); holes filled by the devkit's background interpolation first, density = valid "
                "predictions before filling; 'all' = disp_occ GT, 'noc' = disp_noc GT",
                "EPE = pooled mean |err|; bad-t = |err| > t px (bad-3 is NOT D1)",
            ]
        if k == "middlebury2014":
            return [
                "MiddEval3: bad-t = % of pixels with |err| > t (holes count as bad only without filling; "
                "here holes are filled like the KITTI devkit), avgerr, rms, A50..A99 quantiles of |err|; "
                "nonocc = mask0nocc == 255, all = finite GT; predictions clipped to [0, ndisp]; bad-3 is reported "
                "beside MiddEval3's own thresholds (0.5/1/2/4) but is not one of them",
                "GT is the resolution folder's own disp0GT.pfm (scale 1: Q numbers are Q-resolution numbers)",
                "aggregate = plain mean of per-scene values (the official weighted average is not applied)",
            ]
        if k.startswith("middlebury"):
            return [
                f"Middlebury {k[-4:]}: MiddEval3's definitions (bad-t = % of pixels with |err| > t for t = "
                "0.5/1/2/3/4, avgerr, rms, A50..A99) on all pixels with known GT (8-bit disparity / scale at "
                "the images' resolution, 0 = unknown); no occlusion masks ship with these sets, so there is "
                "no nonocc region; holes filled like the KITTI devkit",
                "aggregate = plain mean of per-scene values",
            ]
        if k == "eth3d":
            return [
                "ETH3D: bad-1/2/4 = % with |err| > t, avgerr, rms on nonocc (mask0nocc == 255) and all; "
                "aggregate = mean of per-scene values"
            ]
        if k == "sceneflow":
            return [
                "Scene Flow: EPE-pooled = sum |err| / sum pixels, EPE-mean-img = mean of per-image EPE, "
                "bad-1/3 pooled; regions 0 <= gt < 192 and all"
            ]
        return [
            "generic layout: KITTI-style definitions (D1 rule, EPE, bad-1/2/3, density), pooled over images"
        ]

    def add(self, sample: Any, disp: np.ndarray, name: str) -> dict[str, Any] | None:
        """Score one sample; ``None`` (and a note) when it has no GT."""
        from stereo_unc.evaluation import metrics as M

        gt = sample.gt
        if gt is None:
            self.n_unscored += 1
            return None
        self.n_scored += 1
        k = self.key
        if k in ("kitti2015", "kitti2012", "generic"):
            if sample.meta.get("gt") == "noc":  # a layout with disp_noc alone (datasets._kitti)
                note = ("no disp_occ GT: 'all' is the non-occluded disp_noc GT, so all-pixel metrics are the "
                        "devkit's noc figures")
                if note not in self.notes:
                    self.notes.append(note)
            obj = sample.masks.get("fg") if sample.has("obj_map") else None
            out: dict[str, Any] = {"all": self._kitti_all.add(disp, gt, obj, name)}
            noc = sample.gt_masked("nonocc") if sample.has("noc") else None
            if noc is not None:
                out["noc"] = self._kitti_noc.add(disp, noc, obj, name)
                self._n_noc += 1
            return out
        if k.startswith("middlebury"):  # 2014, and the 2001-2006 sets (no calib, no masks)
            ndisp = sample.calib.ndisp if sample.has("calib") and sample.calib is not None else None
            m = M.middlebury_metrics(disp, gt, sample.masks.get("nonocc"), ndisp=ndisp)
            self._mean.add(m, name)
            return m
        if k == "eth3d":
            m = M.eth3d_metrics(disp, gt, sample.masks.get("nonocc"))
            self._mean.add(m, name)
            return m
        return self._sf.add(disp, gt, name)

    def report(self) -> dict[str, Any]:
        """Aggregate over the scored images, with ``images`` and ``notes``."""
        k = self.key
        notes = list(self.notes)
        if self.n_unscored:
            notes.append(f"{self.n_unscored} sample(s) without GT were not scored")
        if self.n_scored == 0:
            return {"images": 0, "notes": [*notes, "no sample with GT: no disparity metrics"]}
        if k in ("kitti2015", "kitti2012", "generic"):
            rep: dict[str, Any] = {"all": self._kitti_all.report()}
            if self._n_noc == self.n_scored:
                rep["noc"] = self._kitti_noc.report()
            elif self._n_noc:
                notes.append(
                    f"noc aggregate skipped: only {self._n_noc} of {self.n_scored} images have noc GT"
                )
            else:
                notes.append("noc metrics skipped: no disp_noc GT")
            rep["images"] = self.n_scored
            notes.extend(n for n in rep["all"].pop("notes", []) if n not in notes)
            if "noc" in rep:
                rep["noc"].pop("notes", None)
            rep["notes"] = notes
            return rep
        rep = self._mean.report() if k.startswith("middlebury") or k == "eth3d" else self._sf.report()
        rep["notes"] = [*notes, *rep.get("notes", [])]
        return rep


# ----------------------------------------------------------------------------------- uncertainty metrics


def _subset_params(params: Any, mask: np.ndarray) -> Any:
    import torch

    from stereo_unc import mogel

    m = torch.from_numpy(np.ascontiguousarray(mask))
    return mogel.MoGParams(
        **{f: getattr(params, f)[m] for f in ("logits", "p", "gamma", "nu", "alpha", "beta")}
    )


def uncertainty_pixels(
    disp: np.ndarray, gt: np.ndarray, aleatoric: np.ndarray, epistemic: np.ndarray
) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """What :func:`uncertainty_for_image` scores: the disparity with holes filled as the devkit does, the GT
    (float32), the ``aleatoric`` / ``epistemic`` / ``total`` variance maps, and the mask of pixels where GT,
    disparity and every map are finite."""
    from stereo_unc.classical.fill import kitti_fill

    est = kitti_fill(disp)
    g = np.asarray(gt, dtype=np.float32)
    maps = {"aleatoric": aleatoric, "epistemic": epistemic, "total": aleatoric + epistemic}
    ok = np.isfinite(g) & np.isfinite(est)
    for u in maps.values():
        ok &= np.isfinite(u)
    return est, g, maps, ok


def uncertainty_for_image(
    disp: np.ndarray,
    gt: np.ndarray,
    aleatoric: np.ndarray,
    epistemic: np.ndarray,
    params: Any | None,
    *,
    steps: int = DEFAULT_STEPS,
    levels: Sequence[float] = LEVELS,
    curves: bool = True,
) -> dict[str, Any]:
    """Uncertainty metrics of one image on its finite-GT pixels (see the module docstring).

    ``disp`` is the scored disparity (holes filled as the devkit does), ``aleatoric`` / ``epistemic`` are
    variances (px^2), ``params`` the image's :class:`stereo_unc.mogel.MoGParams` ([H, W, ...], for NLL and
    intervals; ``None`` skips the predictive block).  Returns ``{"aleatoric": {...}, "epistemic": {...},
    "total": {...}, "predictive": {...}, "pixels": n}`` (+ ``curves`` when asked).
    """
    import torch

    from stereo_unc import mogel
    from stereo_unc.evaluation import uncertainty_metrics as U

    est, g, maps, ok = uncertainty_pixels(disp, gt, aleatoric, epistemic)
    n = int(ok.sum())
    out: dict[str, Any] = {"pixels": n}
    if n == 0:
        out["notes"] = ["no pixel with finite GT and uncertainty"]
        return out
    err = np.abs(est[ok].astype(np.float64) - g[ok].astype(np.float64))
    crv: dict[str, Any] = {}
    for kind, u in maps.items():
        uv = np.asarray(u, dtype=np.float64)[ok]
        out[kind] = U.summarise_uncertainty(err, uv, steps=steps)
        if curves:
            crv[kind] = {}
            for metric in ("epe", "bad3"):
                sp = U.sparsification(err, uv, steps, metric)  # type: ignore[arg-type]
                crv[kind][metric] = {
                    "fractions": sp["fractions"].tolist(),
                    "curve": sp["curve"].tolist(),
                    "oracle": sp["oracle"].tolist(),
                }
    if params is not None:
        pv = _subset_params(params, ok)
        gv = torch.from_numpy(g[ok].astype(np.float32)).to(pv.gamma.dtype)
        nll = mogel.mixture_nll(pv, gv).double().cpu().numpy()
        pred: dict[str, Any] = {
            "nll": float(np.mean(nll[np.isfinite(nll)])) if np.isfinite(nll).any() else float("nan")
        }
        g64 = g[ok].astype(np.float64)
        covs = []
        for level in levels:
            lo, hi = mogel.interval(pv, level)
            lo_n, hi_n = lo.double().cpu().numpy(), hi.double().cpu().numpy()
            c = U.coverage(lo_n, hi_n, g64)
            pred[f"coverage@{level:g}"] = c
            pred[f"sharpness@{level:g}"] = U.sharpness(lo_n, hi_n)
            covs.append(c)
        pred["auce"] = U.calibration_curve(list(levels), covs)
        pit = mogel.mixture_cdf(pv, gv).double().cpu().numpy()
        central = np.abs(2.0 * pit - 1.0)
        cal = [float(np.mean(central <= lv)) for lv in CAL_LEVELS]
        pred["calibration"] = {"levels": list(CAL_LEVELS), "coverage": cal}
        pred["auce_curve"] = U.calibration_curve(list(CAL_LEVELS), cal)
        out["predictive"] = pred
    if curves:
        out["curves"] = crv
    return out


class UncertaintyScorer:
    """Aggregates :func:`uncertainty_for_image` results (pixel-pooled predictive block, mean ranking
    metrics)."""

    def __init__(self, levels: Sequence[float] = LEVELS) -> None:
        self.levels = tuple(levels)
        self.items: list[dict[str, Any]] = []

    def add(self, unc: dict[str, Any]) -> None:
        """Add one image's result (ignored when it has no pixel)."""
        if unc.get("pixels", 0) > 0:
            self.items.append(unc)

    def report(self, steps: int = DEFAULT_STEPS) -> dict[str, Any]:
        """Aggregate over the images added."""
        from stereo_unc.evaluation.uncertainty_metrics import calibration_curve

        if not self.items:
            return {"images": 0, "notes": ["no uncertainty metrics: no image with GT and uncertainty"]}
        rep: dict[str, Any] = {"images": len(self.items), "pixels": int(sum(u["pixels"] for u in self.items))}
        for kind in KINDS:
            keys = [k for k in self.items[0][kind] if k not in ("pixels", "steps")]
            rep[kind] = {}
            for k in keys:
                vals = np.array([u[kind].get(k, np.nan) for u in self.items], dtype=np.float64)
                rep[kind][k] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
        if all("curves" in u for u in self.items):
            rep["curves"] = {}
            for kind in KINDS:
                rep["curves"][kind] = {}
                for metric in ("epe", "bad3"):
                    c0 = self.items[0]["curves"][kind][metric]
                    rep["curves"][kind][metric] = {
                        "fractions": c0["fractions"],
                        **{
                            part: np.mean([u["curves"][kind][metric][part] for u in self.items], 0).tolist()
                            for part in ("curve", "oracle")
                        },
                    }
        if all("predictive" in u for u in self.items):
            w = np.array([u["pixels"] for u in self.items], dtype=np.float64)
            pv: dict[str, Any] = {}
            scalar = [
                k
                for k, v in self.items[0]["predictive"].items()
                if isinstance(v, float) and not k.startswith("auce")
            ]
            for k in scalar:
                vals = np.array([u["predictive"][k] for u in self.items], dtype=np.float64)
                ok = np.isfinite(vals)
                pv[k] = float(np.sum(vals[ok] * w[ok]) / np.sum(w[ok])) if ok.any() else float("nan")
            pv["auce"] = calibration_curve(list(self.levels), [pv[f"coverage@{lv:g}"] for lv in self.levels])
            cal = np.array([u["predictive"]["calibration"]["coverage"] for u in self.items], dtype=np.float64)
            cal_cov = (cal * w[:, None]).sum(0) / w.sum()
            pv["calibration"] = {"levels": list(CAL_LEVELS), "coverage": cal_cov.tolist()}
            pv["auce_curve"] = calibration_curve(list(CAL_LEVELS), cal_cov.tolist())
            rep["predictive"] = pv
        rep["steps"] = steps
        rep["notes"] = [
            f"on pixels with finite GT; sparsification: {steps} steps (removed fraction k/{steps}), "
            "curves not "
            "normalised (EPE in px, bad-3 in %); AUC of confidence: bad-3 (|err| > 3 px)",
            "aleatoric / epistemic / total: ranking metrics per uncertainty kind, mean over images",
            "predictive: mixture NLL and interval coverage/width at 50/68/90/95 % (mogel.interval), AUCE "
            "over those levels, calibration curve 5..95 % from the PIT; pooled over pixels "
            "(independent of the kind)",
        ]
        return rep


# ------------------------------------------------------------------------------------------ submission layout


def _method_name(name: str) -> str:
    m = re.sub(r"[^A-Za-z0-9]", "", name)
    return m or "Method"


class SubmissionWriter:
    """Writes predictions in the benchmark's submission layout under ``out_dir``.

    * KITTI 2015 / 2012: ``disp_0/<frame>.png`` (16-bit, d * 256, 0 = hole; the devkit fills holes itself).
    * Middlebury 2014: ``training<R>/<Scene>/disp0<Method>.pfm`` (holes +inf) and ``time<Method>.txt``
      (seconds).
    * ETH3D: ``low_res_two_view/<scene>.pfm`` and ``<scene>.txt`` (``runtime <seconds>``).
    * Scene Flow / generic: ``<name>.pfm``.
    """

    def __init__(
        self, key: str, out_dir: str | Path, method: str, overwrite: bool = False, resolution: str = "Q"
    ) -> None:
        self.key = key
        self.out = Path(out_dir)
        self.method = _method_name(method)
        self.overwrite = overwrite
        self.resolution = str(resolution).upper()

    def paths(self, sample: Any) -> list[Path]:
        """The files one sample's prediction goes to."""
        k, m = self.key, self.method
        if k in ("kitti2015", "kitti2012"):
            return [self.out / "disp_0" / f"{sample.name}.png"]
        if k == "middlebury2014":
            d = self.out / f"training{self.resolution}" / sample.name
            return [d / f"disp0{m}.pfm", d / f"time{m}.txt"]
        if k == "eth3d":
            d = self.out / "low_res_two_view"
            return [d / f"{sample.name}.pfm", d / f"{sample.name}.txt"]
        return [self.out / f"{sample.name}.pfm"]

    def check(self, samples: Sequence[Any]) -> None:
        """Refuse, before any work, an output that exists (unless ``overwrite``)."""
        if self.overwrite:
            return
        for s in samples:
            for p in self.paths(s):
                if p.exists():
                    raise OutputExistsError(
                        f"--save-predictions output {p} exists (use --overwrite to replace it)"
                    )

    def write(self, sample: Any, disp: np.ndarray, seconds: float) -> list[str]:
        """Write one prediction (``disp`` with holes as NaN); returns the paths written."""
        from stereo_unc.io.atomic import atomic_write_text
        from stereo_unc.io.kitti_png import write_kitti_disp
        from stereo_unc.io.pfm import write_pfm

        paths = self.paths(sample)
        for p in paths:
            p.parent.mkdir(parents=True, exist_ok=True)
        if self.key in ("kitti2015", "kitti2012"):
            write_kitti_disp(paths[0], disp, self.overwrite)
        else:
            d = np.where(np.isfinite(disp) & (disp >= 0), disp, np.float32(np.inf)).astype(np.float32)
            write_pfm(paths[0], d, self.overwrite)
            if self.key == "middlebury2014":
                atomic_write_text(paths[1], f"{seconds:.6f}\n", self.overwrite)
            elif self.key == "eth3d":
                atomic_write_text(paths[1], f"runtime {seconds:.6f}\n", self.overwrite)
        return [str(p) for p in paths]


# ------------------------------------------------------------------------------------------ evaluate


def run_label(weights: str, name: str) -> str:
    """Short label of a run: the weights spec (a file's name for a path) and the resolved name if
    different."""
    spec = Path(weights).name if ("/" in weights or Path(weights).suffix) else weights
    return spec if spec == name else f"{spec} ({name})"


def _finite_mean(a: np.ndarray | None, mask: np.ndarray | None = None) -> float | None:
    if a is None:
        return None
    v = np.asarray(a, dtype=np.float64)
    if mask is not None:
        v = v[mask]
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def evaluate(
    data: DatasetSpec,
    weights: str = "default",
    *,
    max_disp: int | None = None,
    threads: int | None = None,
    device: str = "cpu",
    photometric: str = "auto",
    save_predictions: str | Path | None = None,
    method: str | None = None,
    overwrite: bool = False,
    steps: int = DEFAULT_STEPS,
    curves: bool = True,
    predictor: Any | None = None,
    on_sample: Callable[[str], None] | None = None,
    corrupt: Callable[[Any, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[str, Any]:
    """Evaluate ``weights`` on the samples of ``data``; returns a JSON-ready dict.

    Keys: ``dataset``, ``root``, ``weights`` (the predictor's description), ``options``, ``protocol`` (lines
    stating the metric conventions), ``per_image`` (list: ``name``, ``max_disp_requested`` (None: estimated),
    ``max_disp`` (searched, a multiple of 16) and its source, ``time_s``,
    ``disparity`` metrics, ``uncertainty`` metrics or ``None``, ``mean_aleatoric`` / ``mean_epistemic`` over
    all pixels, ``notes``), ``aggregate`` (``disparity``, ``uncertainty``), ``notes`` and ``files`` (written
    predictions).  ``photometric`` (``auto`` / ``on`` / ``off``) chooses the predictor's photometric stage (see
    :class:`Predictor`).  ``predictor`` may be given to reuse a loaded :class:`Predictor` (``weights`` and
    ``photometric`` are then only labels).  ``corrupt(sample, left, right) -> (left, right)`` replaces each
    pair's images before prediction (e.g. :mod:`stereo_unc.classical.corrupt`; GT unchanged).  Raises the
    errors of :mod:`stereo_unc.errors` for bad options, layouts and weights.
    """
    from stereo_unc.lite.select import open_predictor

    if steps < 2:
        raise OptionError(f"sparsification steps must be >= 2, got {steps}")
    key = data.dataset
    samples = open_samples(data)
    if predictor is None:
        # the one runtime rule (stereo_unc.lite.select): the NLL and coverage need the MoG-EL parameters (torch)
        predictor = open_predictor(weights, device=device, needs_params=True, threads=threads, photometric=photometric)
    writer = None
    if save_predictions is not None:
        writer = SubmissionWriter(
            key, save_predictions, method or predictor.name, overwrite, data.resolution or "Q"
        )
        writer.check(samples)
    scorer = DisparityScorer(key)
    unc_scorer = UncertaintyScorer()
    per_image: list[dict[str, Any]] = []
    files: list[str] = []
    notes: list[str] = []
    if not predictor.has_uncertainty:
        notes.append(f"weights {predictor.name!r} have no MoG-EL heads: uncertainty metrics skipped")
    for s in samples:
        md, src = (max_disp, "given") if max_disp is not None else default_max_disp(key, s)
        t0 = time.perf_counter()
        left_img, right_img = s.left, s.right
        if corrupt is not None:
            left_img, right_img = corrupt(s, left_img, right_img)
        pred = predictor.predict(left_img, right_img, max_disp=md, keep_params=predictor.has_uncertainty)
        seconds = float(pred.meta.get("timings_s", {}).get("total", time.perf_counter() - t0))
        disp = metric_disparity(pred)
        rec: dict[str, Any] = {
            "name": s.name,
            "max_disp_requested": md,
            "max_disp": pred.meta.get("max_disp"),
            "max_disp_source": src if md is not None else pred.meta.get("max_disp_source", src),
            "time_s": round(seconds, 4),
            "notes": list(s.notes),
        }
        rec["disparity"] = scorer.add(s, disp, s.name)
        rec["uncertainty"] = None
        if predictor.has_uncertainty and pred.aleatoric is not None and pred.epistemic is not None:
            rec["mean_aleatoric"] = _finite_mean(pred.aleatoric)
            rec["mean_epistemic"] = _finite_mean(pred.epistemic)
            if "novelty" in pred.meta:  # how far the pair lies outside the ensemble's training images
                rec["novelty"] = pred.meta["novelty"]["novelty"]
            if s.gt is not None:
                rec["uncertainty"] = uncertainty_for_image(
                    disp, s.gt, pred.aleatoric, pred.epistemic, pred.params, steps=steps, curves=curves
                )
                unc_scorer.add(rec["uncertainty"])
        if writer is not None:
            files.extend(writer.write(s, disp, seconds))
        per_image.append(rec)
        if on_sample is not None:
            on_sample(s.name)
    agg: dict[str, Any] = {"disparity": scorer.report()}
    agg["uncertainty"] = unc_scorer.report(steps) if predictor.has_uncertainty else None
    if predictor.has_uncertainty:
        me = [r["mean_epistemic"] for r in per_image if r.get("mean_epistemic") is not None]
        ma = [r["mean_aleatoric"] for r in per_image if r.get("mean_aleatoric") is not None]
        agg["mean_epistemic"] = float(np.mean(me)) if me else None
        agg["mean_aleatoric"] = float(np.mean(ma)) if ma else None
        nov = [r["novelty"] for r in per_image if "novelty" in r]
        if nov:
            agg["novelty"] = {"mean": float(np.mean(nov)), "images_outside": int(sum(n > 0 for n in nov)),
                              "images": len(nov)}
    return {
        "dataset": key,
        "root": str(data.root) if data.root is not None else None,
        "weights": predictor.describe(),
        "label": run_label(weights, predictor.name),
        "options": {
            "resolution": data.resolution,
            "pass": data.pass_,
            "max_disp": max_disp,
            "limit": data.limit,
            "photometric": photometric,
            "steps": steps,
            "device": str(getattr(predictor, "device", device)),
        },
        "protocol": scorer.protocol(),
        "per_image": per_image,
        "aggregate": agg,
        "notes": notes,
        "files": files,
    }
