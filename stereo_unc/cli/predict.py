"""``stereo-unc predict``: disparity + uncertainty for one pair or a folder of pairs."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import typer

from stereo_unc.cli.common import JSON_HELP, check_json_target, emit_json


def predict(
    left: str = typer.Argument(None, help="Left image, glob or directory."),
    right: str = typer.Argument(None, help="Right image, glob or directory (same count as LEFT)."),
    out: Path = typer.Option(..., "-o", "--out", help="Output directory (created if missing)."),
    pairs: str = typer.Option(None, "--pairs", help="Text file with one 'left right' pair per line."),
    match: str = typer.Option("sorted", "--match", help="Pair globs/directories by 'sorted' order or by 'stem'."),
    shard: str = typer.Option(None, "--shard", help="I/N: process every N-th pair starting at the I-th."),
    weights: str = typer.Option("default", "--weights", help="Weights: a registered name, a checkpoint path, "
                                "or 'sgbm' (classical comparator)."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or auto."),
    runtime: str = typer.Option("auto", "--runtime", help="auto, torch or lite: lite runs weights whose record has "
                                "ONNX graphs (the default) with numpy + OpenCV, without importing torch; auto "
                                "takes it on --device cpu without --amp or --batch > 1."),
    threads: int = typer.Option(None, "--threads", help="CPU threads for torch and OpenCV."),
    downsample: int = typer.Option(None, "--downsample", help="STTR attention stride (STTR weights only)."),
    scale: float = typer.Option(1.0, "--scale", help="Run at this fraction of the size, upscale the result."),
    max_disp: int = typer.Option(None, "--max-disp", help="Largest disparity to search (px at input size); "
                                 "default: calib ndisp, else a coarse pass estimates it where the weights' "
                                 "pipeline declares a range (not STTR: it searches its own)."),
    photometric: str = typer.Option("auto", "--photometric", help="auto: the photometric steps the weights record "
                                    "declares (view matching, exposure gain, smoothing of very noisy pairs; none "
                                    "for STTR and SGBM); on: all of them; off: none."),
    amp: bool = typer.Option(False, "--amp", help="Mixed precision (CUDA only)."),
    batch: int = typer.Option(1, "--batch", help="Pairs per network pass (pairs of one size are batched)."),
    formats: list[str] = typer.Option([], "--format", help="Extra disparity formats: kitti-png, tiff, npy "
                                      "(repeatable). The PFM is always written."),
    mask_occluded: bool = typer.Option(False, "--mask-occluded", help="Write occluded pixels as 'no value'."),
    confidence_density: float = typer.Option(None, "--confidence-density", help="Keep this fraction (0-1] of "
                                             "the most confident pixels, the rest 'no value'."),
    interval: list[float] = typer.Option([], "--interval", help="Also write the half-width (px) of the central "
                                         "predictive interval at this level, e.g. 0.68 (repeatable; MoG-EL "
                                         "weights, torch runtime; several seconds per level and megapixel)."),
    calib: str = typer.Option(None, "--calib", help="Middlebury calib.txt: writes depth (m) TIFF and a PLY."),
    focal: float = typer.Option(None, "--focal", help="Focal length in px (with --baseline, instead of --calib)."),
    baseline: float = typer.Option(None, "--baseline", help="Baseline in metres (with --focal)."),
    doffs: float = typer.Option(0.0, "--doffs", help="Principal point x difference (px), as Middlebury doffs."),
    max_memory: float = typer.Option(None, "--max-memory", help="Memory budget in GB (default 4, or "
                                     "$STEREO_UNC_MAX_MEMORY_GB): larger images are tiled in row bands."),
    tile: int = typer.Option(None, "--tile", help="Force tiling in full-width bands of this many rows."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs."),
    skip_existing: bool = typer.Option(False, "--skip-existing", help="Skip pairs whose outputs are complete."),
    fail_fast: bool = typer.Option(False, "--fail-fast", help="Stop at the first failing pair."),
    json_path: str = typer.Option(None, "--json", help=JSON_HELP),
) -> None:
    """Predict disparity, aleatoric / epistemic uncertainty and the component map; write raw and coloured files."""
    t_cmd = time.perf_counter()
    startup = process_age()
    from stereo_unc.errors import StereoUncError
    from stereo_unc.lite.select import choose_runtime
    from stereo_unc.process import prefault_heap, settle_gc

    refused: StereoUncError | None = None  # reported as one line inside the try below
    try:
        chosen = choose_runtime(runtime, weights, device=device, amp=amp, batch=batch)
        if interval and chosen == "lite":  # the intervals solve the mixture from its parameters (torch)
            if runtime == "lite":
                from stereo_unc.errors import OptionError

                raise OptionError("--interval needs the torch runtime (use --runtime torch or auto)")
            chosen = "torch"
    except StereoUncError as e:
        chosen, refused = "torch", e
    # page in the first prediction's memory on the idle core while torch imports (see prefault_heap)
    heap_ready = prefault_heap(prefault_bytes(left, weights, device, chosen))
    if pairs is None and (threads is None or threads > 1):  # the first pair's SGBM work on the idle core too
        from stereo_unc.inference.early import calib_ndisp
        from stereo_unc.inference.early import start as start_early  # (stereo_unc.inference.early)

        start_early(left, right, weights, max_disp if max_disp is not None else calib_ndisp(calib), scale, threads,
                    photometric)
    try:
        from stereo_unc.inference import pairs as P
        from stereo_unc.inference.intervals import check_levels
        from stereo_unc.inference.options import PredictOptions
        from stereo_unc.inference.run import check_sizes, load_calib, predict_pairs
        from stereo_unc.lite.select import open_predictor

        if refused is not None:
            raise refused
        if chosen == "lite":  # numpy + OpenCV only: torch is not imported for the lite runtime (stereo_unc.lite)
            import stereo_unc.lite.predictor  # noqa: F401 - counted in the imports' time, as torch is below
        else:
            import stereo_unc.inference.predictor  # noqa: F401

        process: dict[str, float] = {} if startup is None else {"startup": startup}
        process["imports"] = time.perf_counter() - t_cmd

        check_json_target(json_path, overwrite)
        if batch < 1:
            from stereo_unc.errors import OptionError

            raise OptionError(f"--batch must be >= 1, got {batch}")
        found = P.find_pairs(left, right, pairs, match)
        stems_all = P.unique_stems(found)
        selected = P.shard(list(zip(found, stems_all, strict=True)), shard)  # type: ignore[arg-type]
        todo = [p for p, _ in selected]
        stems = [s for _, s in selected]
        check_sizes(todo)
        cal = load_calib(calib)
        if cal is not None and max_disp is None and cal.ndisp:
            max_disp = int(cal.ndisp)
        opts = PredictOptions(out_dir=out, max_disp=max_disp, scale=scale, formats=tuple(formats),
                              mask_occluded=mask_occluded, confidence_density=confidence_density, calib=cal,
                              focal=focal, baseline_m=baseline, doffs=doffs, overwrite=overwrite,
                              skip_existing=skip_existing, fail_fast=fail_fast, max_memory_gb=max_memory, tile=tile,
                              batch=batch, process_timings=process, intervals=check_levels(interval))
        t = time.perf_counter()
        predictor = open_predictor(weights, runtime, device=device, amp=amp, batch=batch, chosen=chosen,
                                   lefts=[a for a, _ in todo], opts=opts, threads=threads, downsample=downsample,
                                   photometric=photometric)
        if opts.intervals and not predictor.K:
            from stereo_unc.errors import OptionError

            raise OptionError(f"--interval needs MoG-EL weights (a predictive distribution); {weights} has none")
        process["load"] = time.perf_counter() - t
        settle_gc()  # imports and weights done (stereo_unc.process.quiet_gc)
        heap_ready()  # before any pair is decoded: the first tensors reuse the paged-in heap
        show = sys.stderr.isatty() and json_path != "-"
        records = []
        if show and len(todo) > 1:
            from rich.progress import Progress

            from stereo_unc.cli.common import err_console

            with Progress(console=err_console, transient=True) as prog:
                task = prog.add_task("predict", total=len(todo))
                records = predict_pairs(predictor, todo, stems, opts, on_done=lambda r: prog.advance(task))
        else:
            records = predict_pairs(predictor, todo, stems, opts)
        failed = [r for r in records if r.get("status") == "failed"]
        if json_path:
            emit_json(records if len(records) != 1 else records[0], json_path, overwrite)
        if json_path != "-":
            done = sum(r.get("status") == "ok" for r in records)
            skipped = sum(r.get("status") == "skipped" for r in records)
            if len(records) == 1 and records[0].get("status") == "ok":
                r = records[0]
                secs = r["timings_s"].get("total", 0)
                print(f"wrote {len(r['files']) + 1} files to {out} ({secs:.2f} s)", file=sys.stderr)
            elif len(records) > 1:
                for r in failed:
                    print(f"failed: {r['inputs']['left']}: {r['error']}", file=sys.stderr)
                print(f"{done} done, {skipped} skipped, {len(failed)} failed -> {out}", file=sys.stderr)
        if failed:
            first = failed[0]
            msg = first["error"] if len(records) == 1 else \
                f"{len(failed)} of {len(records)} pairs failed (first: {first['error']})"
            err = StereoUncError(msg)
            err.exit_code = int(first.get("exit_code", 1))
            raise err
    finally:
        from stereo_unc.classical import ahead

        ahead.clear()  # whatever the early start filed and no pair took
        settle_gc()
        heap_ready()  # idempotent: also when the command fails before its first pair


#: heap paged in ahead of the first prediction, per pixel of its left image, at most PREFAULT_MAX_BYTES; none for
#: images that would want four times that (they are tiled, and their bands map their own memory). The default's
#: cold 741x497 predict peaks at 0.63 GB RSS without it; 800 B/px is reused in full (the same peak and fault
#: count), while the 2400 B/px sized for the older, larger footprint raised the peak to 1.2 GB and the faults
#: from 140 k to 280 k (and a larger process also takes longer to end: ~0.1 s per GB). The lite runtime peaks at
#: ~2.2 KB/px (cv2.dnn keeps each graph's layer outputs): 2000 B/px took its cold run from 1.88-2.02 s (800 B/px)
#: and 1.93-2.21 s (none) to 1.70-1.84 s, three interleaved runs each
PREFAULT_BYTES_PER_PX = {"torch": 800, "lite": 2000}
PREFAULT_MAX_BYTES = 900 << 20


def prefault_bytes(left: str | None, weights: str, device: str, runtime: str = "torch") -> int:
    """How much heap to page in ahead of the first prediction (stereo_unc.process.prefault_heap): from the PNG
    header of ``left`` when it is one PNG file (0 for anything else, SGBM and other devices, and large images),
    :data:`PREFAULT_BYTES_PER_PX` of the ``runtime`` per pixel, at most :data:`PREFAULT_MAX_BYTES` and an eighth
    of the memory available now."""
    if not left or weights == "sgbm" or device != "cpu":
        return 0
    try:
        with open(left, "rb") as f:
            head = f.read(24)
    except OSError:
        return 0
    if len(head) < 24 or not head.startswith(b"\x89PNG\r\n\x1a\n") or head[12:16] != b"IHDR":
        return 0
    import struct

    w, h = struct.unpack(">II", head[16:24])
    want = PREFAULT_BYTES_PER_PX.get(runtime, PREFAULT_BYTES_PER_PX["torch"]) * w * h
    if want > 4 * PREFAULT_MAX_BYTES:
        return 0
    want = min(want, PREFAULT_MAX_BYTES)
    from stereo_unc.process import meminfo_available

    avail = meminfo_available()
    if avail is None:
        return 0
    return int(min(want, avail // 8))


def process_age() -> float | None:
    """Seconds since this process started (Linux: /proc, 10 ms resolution; None elsewhere): the interpreter's
    start-up, the CLI's imports and argument parsing before a command runs."""
    from stereo_unc.process import process_age as age

    return age()


def register(app: typer.Typer) -> None:
    app.command("predict")(predict)
