"""Profiling runs: count the FLOPs, time the stages and measure the memory of a predictor; build the records.

Everything runs through :class:`stereo_unc.inference.predictor.Predictor` (the one forward pass): FLOPs are
counted on ``Predictor.forward``'s computation (:func:`stereo_unc.profiling.flops.count_network`) and latency
is measured on ``Predictor.predict`` with forward hooks on the stage modules.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from stereo_unc.errors import OptionError
from stereo_unc.profiling import report
from stereo_unc.profiling.flops import architecture_stage_flops, count_network
from stereo_unc.profiling.memory import peak_memory
from stereo_unc.profiling.stages import RESIDUAL_STAGE, StageTimer, count_params, exclusive, model_stages
from stereo_unc.profiling.subject import (
    SYNTHETIC_SOURCE,
    arch_config,
    inputs,
    load_predictor,
    search_range,
    synthetic_max_disp,
    synthetic_pair,
)

_MAX_DISP_DEFAULT = "synthetic-input default: min(192, W/2)"


def _resolve_range(predictor: Any, left: np.ndarray, right: np.ndarray, max_disp: int | None
                   ) -> tuple[int, str, float | None]:
    """(disparity search range, where it came from, seconds of the coarse estimate or None)."""
    from stereo_unc.inference.predictor import estimate_max_disp

    if max_disp is None:
        t = time.perf_counter()
        max_disp = estimate_max_disp(left, right)
        return search_range(left.shape[1], max_disp), "coarse pass (as predict)", time.perf_counter() - t
    if max_disp < 1:
        raise OptionError(f"--max-disp must be >= 1, got {max_disp}")
    return search_range(left.shape[1], max_disp), "given", None


def _sgbm_prior(predictor: Any, left: np.ndarray, right: np.ndarray, md: int
                ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The SGBM disparity and validity a hybrid model with an SGBM prior takes (None for other models)."""
    model = predictor.model
    if model is None or predictor.family != "hybrid" or model.cfg.prior != "sgbm":
        return None
    from stereo_unc.classical.sgbm import sgbm

    res = sgbm(left, right, md)
    return (torch.from_numpy(res.disparity)[None, None].to(predictor.device),
            torch.from_numpy(res.valid.astype(np.float32))[None, None].to(predictor.device))


def _time_runs(predictor: Any, left: np.ndarray, right: np.ndarray, md: int, stages: list[tuple[str, str]],
               repeats: int, warmup: int, timed: Any = None) -> tuple[list[float], dict[str, list[float]],
                                                                   dict[str, list[float]], dict[str, Any]]:
    """``warmup`` untimed and ``repeats`` timed ``predict`` calls of ``timed`` (default ``predictor``, the torch
    predictor whose modules the stage timer hooks; a lite predictor has no modules to hook).

    Returns (end-to-end seconds, exclusive seconds per stage path, seconds per pipeline step, peak memory).
    """
    timed = predictor if timed is None else timed
    model = predictor.model if timed is predictor else None
    cuda = predictor.device.type == "cuda"
    timer = StageTimer(model, [p for _, p in stages], cuda) if model is not None else None
    e2e: list[float] = []
    per_stage: dict[str, list[float]] = defaultdict(list)
    pipeline: dict[str, list[float]] = defaultdict(list)
    mem: dict[str, Any] = {}
    if not repeats:
        return e2e, per_stage, pipeline, mem
    try:
        for _ in range(warmup):
            timed.predict(left, right, max_disp=md)
        with peak_memory(predictor.device) as mem:
            for _ in range(repeats):
                if timer is not None:
                    timer.reset()
                if cuda:
                    torch.cuda.synchronize(predictor.device)
                t0 = time.perf_counter()
                pred = timed.predict(left, right, max_disp=md)
                if cuda:
                    torch.cuda.synchronize(predictor.device)
                e2e.append(time.perf_counter() - t0)
                tm = pred.meta.get("timings_s", {})
                for key in ("sgbm", "network", "moments"):
                    if key in tm:
                        pipeline[key].append(float(tm[key]))
                if timer is not None:
                    for p, v in exclusive(dict(timer.seconds), stages, float(tm.get("network", 0.0))).items():
                        per_stage[p].append(v)
    finally:
        if timer is not None:
            timer.remove()
    return e2e, per_stage, pipeline, mem


def profile_predictor(predictor: Any, left: np.ndarray, right: np.ndarray, *, max_disp: int | None = None,
                      repeats: int = 5, warmup: int = 1, flops_device: str = "auto",
                      model_info: dict[str, Any] | None = None, input_info: dict[str, Any] | None = None,
                      timed: Any = None) -> dict[str, Any]:
    """Profile one loaded predictor on one pair (uint8 RGB [H, W, 3]); returns the record (:data:`SCHEMA`).

    FLOPs and parameters are counted on the torch ``predictor``'s modules. ``repeats`` timed runs of ``predict``
    after ``warmup`` untimed ones (``repeats=0``: FLOPs and parameters only), of ``timed`` where given (the lite
    predictor the runtime rule chose: end-to-end and pipeline-step times, no per-module times), else of
    ``predictor``. ``max_disp`` defaults to a coarse estimate (pair) as ``predict`` makes it.
    """
    if repeats < 0 or warmup < 0:
        raise OptionError(f"--repeats and --warmup must be >= 0, got {repeats} and {warmup}")
    h, w = left.shape[:2]
    predictor._check(left, right)
    md, md_source, range_s = _resolve_range(predictor, left, right, max_disp)
    model, family = predictor.model, predictor.family
    stages = model_stages(model, family) if model is not None else []
    inp = {"height": h, "width": w, "megapixels": h * w / 1e6, "max_disp": md, "max_disp_source": md_source,
           "range_estimate_s": range_s, "downsample": predictor.downsample, **(input_info or {})}
    stride = None
    if family == "sttr" and model is not None:
        stride = inp["downsample_used"] = predictor.downsample or model.cfg.downsample

    params = count_params(model, stages) if model is not None else {"": 0}
    executed: dict[str, Any] | None = None
    ex_stage: dict[str, float] = {}
    arch_stage: dict[str, float] = {}
    if model is not None:
        prior = _sgbm_prior(predictor, left, right, md)
        executed = count_network(predictor, left, right, md, prior, flops_device)
        ex_stage = exclusive({k: float(v) for k, v in executed["by_module"].items()}, stages,
                             float(executed["total"]))
        arch_stage = architecture_stage_flops(model, family, ex_stage, h, w, stride)
    arch_total = int(round(sum(arch_stage.values()))) if model is not None else None

    e2e, per_stage, pipeline, mem = _time_runs(predictor, left, right, md, stages, repeats, warmup, timed)
    runtime = (timed or predictor).describe().get("runtime", "torch")

    rows: list[dict[str, Any]] = []
    if model is None or (family == "hybrid" and model.cfg.prior == "sgbm"):
        rows.append(report.stage_row("sgbm", None, None, None, 0, report.summary(pipeline["sgbm"]),
                                     "OpenCV SGBM + hole filling: timed, FLOPs not counted", arch_total))
    if model is not None:
        residual = (RESIDUAL_STAGE.get(family, "other"), "")
        if family == "hybrid":  # the local cost is built after the coarse matcher, before the U-Net
            order = [s for s in stages if s[1] == "coarse"] + [residual] + [s for s in stages if s[1] != "coarse"]
        else:
            order = [*stages, residual]
        for name, path in order:
            rows.append(report.stage_row(name, path or None, int(round(arch_stage[path])),
                                         int(round(ex_stage[path])), params.get(path, 0),
                                         report.summary(per_stage.get(path, [])), None, arch_total))
        if predictor.K:
            rows.append(report.stage_row("MoG-EL moments", None, None, None, 0,
                                         report.summary(pipeline["moments"]),
                                         "activation + moments (stereo_unc.mogel): timed, not counted",
                                         arch_total))

    cuda = predictor.device.type == "cuda"
    lat = {"warmup": warmup if repeats else 0, "repeats": repeats, "end_to_end": report.summary(e2e),
           "network": report.summary(pipeline.get("network", [])), "samples_s": [round(v, 6) for v in e2e],
           "runtime": runtime,
           "scope": f"predict of the {runtime} runtime on in-memory arrays (disparity range given, no file I/O); "
                    + ("stage times from forward hooks" + (" with CUDA synchronisation" if cuda else "")
                       if runtime == "torch" else "no per-module times (the graphs run inside cv2.dnn)")}
    med, net_med = lat["end_to_end"]["median_s"], lat["network"]["median_s"]
    ex_total = None if executed is None else int(executed["total"])
    total_params = int(sum(params.values()))
    return {
        "schema": report.SCHEMA,
        "model": {"name": predictor.name, "family": family, "K": predictor.K, "params": total_params,
                  "params_m": total_params / 1e6, "config": report.config_dict(model), **(model_info or {}),
                  "sha256": predictor.describe().get("sha256") or None},
        "input": inp,
        "device": report.device_info(predictor.device),
        "flops": report.flops_record(family, arch_total, executed),
        "stages": rows,
        "latency": lat,
        "memory": mem or None,
        "throughput": {
            "megapixels_per_s": None if not med else h * w / 1e6 / med,
            "gflops_per_s": None if not net_med or not ex_total else ex_total / 1e9 / net_med,
            "note": "megapixels/s from the end-to-end median; GFLOP/s = executed FLOPs / network median",
        },
    }


def _synthetic_range(max_disp: int | None, width: int, info: dict[str, Any]) -> int | None:
    """The disparity range for synthetic input when none is given (noted in ``info``)."""
    if max_disp is None and info["source"] == SYNTHETIC_SOURCE:
        info["max_disp_source"] = _MAX_DISP_DEFAULT
        return synthetic_max_disp(width)
    return max_disp


def profile_model(weights: str = "default", *, arch: str | None = None, heads: int | None | str = "default",
                  size: tuple[int, int] | None = None, pair: tuple[str, str] | None = None,
                  pair_arrays: tuple[np.ndarray, np.ndarray] | None = None, downsample: int | None = None,
                  device: str = "cpu", threads: int | None = None, repeats: int = 5, warmup: int = 1,
                  max_disp: int | None = None, flops_device: str = "auto", runtime: str = "torch") -> dict[str, Any]:
    """Profile ``weights`` (or the untrained architecture ``arch`` with ``heads`` MoG components).

    Input: ``pair`` (two image files), ``pair_arrays`` (uint8 RGB), or a synthetic pair of ``size`` (H, W),
    default 384x1248. ``max_disp`` defaults to 192 for synthetic input, else a coarse estimate. ``runtime``
    (``auto`` / ``torch`` / ``lite``): which runtime is timed, by the rule ``predict`` uses
    (stereo_unc.lite.select); FLOPs and parameters are always the torch modules'. Returns the record described by
    :data:`SCHEMA` (see :func:`profile_predictor`).
    """
    if sum(x is not None for x in (size, pair, pair_arrays)) > 1:
        raise OptionError("give either a size or a pair, not both")
    left, right, info = inputs(size, pair, pair_arrays)
    max_disp = _synthetic_range(max_disp, left.shape[1], info)
    predictor, minfo = load_predictor(weights, arch=arch, heads=heads, device=device, threads=threads,
                                      downsample=downsample)
    timed = None
    if arch is None:
        from stereo_unc.lite.select import choose_runtime, open_predictor

        chosen = choose_runtime(runtime, weights, device=device)
        if chosen == "lite":
            timed = open_predictor(weights, runtime, device=device, chosen=chosen, threads=threads,
                                   downsample=downsample)
    elif runtime == "lite":
        raise OptionError("--runtime lite: an untrained --arch model has no lite graphs (use --runtime torch)")
    return profile_predictor(predictor, left, right, max_disp=max_disp, repeats=repeats, warmup=warmup,
                             flops_device=flops_device, model_info=minfo, input_info=info, timed=timed)


def _cfg_name(cfg: Any) -> str:
    return str(getattr(cfg, "name", None) or getattr(cfg, "prior", None) or type(cfg).__name__)


def compare_mog(weights: str = "default", *, arch: str | None = None, ks: Sequence[int] = (1, 20),
                size: tuple[int, int] | None = None, pair: tuple[str, str] | None = None,
                downsample: int | None = None, device: str = "cpu", threads: int | None = None,
                repeats: int = 5, warmup: int = 1, max_disp: int | None = None,
                flops_device: str = "auto") -> dict[str, Any]:
    """The same backbone without heads and with K-component heads (untrained): the overhead of MoG-EL.

    The architecture is ``arch`` or that of the ``weights`` model. Returns :data:`COMPARE_SCHEMA`: the
    profile of each variant and the overhead table next to the paper's numbers (:data:`PAPER_OVERHEAD`).
    """
    if arch is not None:
        family, cfg = arch_config(arch)
    else:
        p, _ = load_predictor(weights, device="cpu")
        if p.model is None:
            raise OptionError(f"--compare-mog needs a network; weights {p.name!r} are classical")
        family, cfg = p.family, p.model.cfg
        del p
    left, right, info = inputs(size, pair, None)
    max_disp = _synthetic_range(max_disp, left.shape[1], info)
    variants: list[dict[str, Any]] = []
    for k in (None, *ks):
        pred, minfo = load_predictor(family_cfg=(family, cfg), heads=k, device=device, threads=threads,
                                     downsample=downsample)
        rec = profile_predictor(pred, left, right, max_disp=max_disp, repeats=repeats, warmup=warmup,
                                flops_device=flops_device, model_info=minfo, input_info=info)
        rec["variant"] = "no heads" if k is None else f"K={k}"
        variants.append(rec)
        del pred
    base = variants[0]
    rows = [{"variant": v["variant"], **report.overhead(base, v)} for v in variants[1:]]
    return {"schema": report.COMPARE_SCHEMA, "family": family, "config": _cfg_name(cfg), "input": base["input"],
            "device": base["device"], "variants": variants, "overhead": rows,
            "paper": dict(report.PAPER_OVERHEAD),
            "note": "untrained variants of one architecture (cost does not depend on the weights); "
                    "latency from the end-to-end median of Predictor.predict; GFLOPs: architecture count"}


def sweep(weights: str = "default", *, arch: str | None = None, heads: int | None | str = "default",
          sizes: Sequence[tuple[int, int]] = ((256, 512), (384, 768), (384, 1248)),
          downsample: int | None = None,
          device: str = "cpu", threads: int | None = None, repeats: int = 3, warmup: int = 1,
          max_disp: int | None = None, flops_device: str = "auto") -> dict[str, Any]:
    """Profile one model at several sizes (synthetic pairs): how FLOPs, latency and memory grow."""
    if not sizes:
        raise OptionError("--sweep needs at least one --size")
    predictor, minfo = load_predictor(weights, arch=arch, heads=heads, device=device, threads=threads,
                                      downsample=downsample)
    points = []
    for h, w in sizes:
        left, right = synthetic_pair(h, w)
        info = {"source": SYNTHETIC_SOURCE, "max_disp_source": "given" if max_disp else _MAX_DISP_DEFAULT}
        points.append(profile_predictor(predictor, left, right, max_disp=max_disp or synthetic_max_disp(w),
                                        repeats=repeats, warmup=warmup, flops_device=flops_device,
                                        model_info=minfo, input_info=info))
    base = points[0]
    return {"schema": report.SWEEP_SCHEMA, "model": base["model"], "device": base["device"],
            "rows": report.sweep_rows(points), "points": points}
