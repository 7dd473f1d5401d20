"""``stereo-unc profile``: FLOPs (architecture and executed), parameters, latency and peak memory per stage
(stereo_unc.profiling)."""

from __future__ import annotations

import sys
from typing import Any

import typer

from stereo_unc.cli.common import JSON_HELP, check_json_target, emit_json


def _f(v: float | None, fmt: str = "{:.3f}", none: str = "-") -> str:
    return none if v is None else fmt.format(v)


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{1000.0 * v:.1f}"


def _flops_lines(fl: dict[str, Any], family: str) -> list[str]:
    """The architecture and executed totals, each labelled; one line when they are the same."""
    arch, ex = fl["architecture"], fl["executed"]
    if arch["total"] is None:
        return ["GFLOPs: - (no network)"]
    if not fl["differ"]:
        return [f"GFLOPs: {arch['gflops']:.2f} (architecture = executed; counted on {ex['counted_on']}: "
                f"{arch['basis']})"]
    who = "as the official code counts" if family == "sttr" else "the architecture"
    return [f"architecture GFLOPs ({who}): {arch['gflops']:.2f} ({arch['basis']})",
            f"executed GFLOPs (this implementation): {ex['gflops']:.2f} (counted on {ex['counted_on']}; "
            f"{100.0 * ex['total'] / arch['total']:.1f} % of the architecture's)"]


def _print_profile(rec: dict[str, Any], out: Any) -> None:
    from rich.table import Table

    m, inp, lat, fl = rec["model"], rec["input"], rec["latency"], rec["flops"]
    both = fl["differ"]
    title = (f"{m['name']} ({m['family']}, K={m['K'] or 'none'}) at {inp['height']}x{inp['width']} "
             f"on {rec['device']['device']} ({rec['device']['threads']} threads)")
    t = Table(title=title)
    cols = ["stage", "arch GFLOPs", "exec GFLOPs"] if both else ["stage", "GFLOPs"]
    for col in (*cols, "% FLOPs", "params (M)", "median ms", "p90 ms"):
        t.add_column(col, justify="left" if col == "stage" else "right")
    for s in rec["stages"]:
        flops = [_f(s["gflops"], "{:.2f}")] + ([_f(s["executed_gflops"], "{:.2f}")] if both else [])
        t.add_row(s["name"] + (" *" if s.get("note") else ""), *flops,
                  _f(s["flops_percent"], "{:.1f}"), _f(s["params"] / 1e6, "{:.4f}"), _ms(s["median_s"]),
                  _ms(s["p90_s"]))
    totals = [_f(fl["architecture"]["gflops"], "{:.2f}")] + ([_f(fl["executed"]["gflops"], "{:.2f}")]
                                                             if both else [])
    t.add_row("total", *totals, "100.0" if fl["architecture"]["gflops"] else "-",
              _f(m["params_m"], "{:.4f}"), _ms(lat["end_to_end"]["median_s"]),
              _ms(lat["end_to_end"]["p90_s"]))
    out.print(t)
    for s in rec["stages"]:
        if s.get("note"):
            out.print(f"  * {s['name']}: {s['note']}")
    for line in _flops_lines(fl, m["family"]):
        out.print(line)
    size = m.get("file_size_bytes")
    mib = None if size is None else size / 2**20
    out.print(f"model file: {_f(mib, '{:.2f}')} MiB ({m.get('file_size_note')})")
    if lat["repeats"]:
        mem = rec["memory"] or {}
        tp = rec["throughput"]
        out.print(f"latency ({lat.get('runtime', 'torch')} runtime): end to end median "
                  f"{_ms(lat['end_to_end']['median_s'])} ms, "
                  f"p90 {_ms(lat['end_to_end']['p90_s'])} ms; "
                  f"network median {_ms(lat['network']['median_s'])} ms "
                  f"({lat['warmup']} warm-up, {lat['repeats']} timed)")
        out.print(f"peak memory: {_f(mem.get('peak_mib'), '{:.0f}')} MiB ({mem.get('kind')}; before: "
                  f"{_f(mem.get('baseline_mib'), '{:.0f}')} MiB); "
                  f"{_f(tp['megapixels_per_s'], '{:.3f}')} MP/s, "
                  f"{_f(tp['gflops_per_s'], '{:.1f}')} GFLOP/s achieved (executed FLOPs)")
    else:
        out.print("latency: not measured (--repeats 0)")
    out.print(f"disparity range {inp['max_disp']} ({inp['max_disp_source']})")
    out.print(f"counted: {fl['counted']}")
    out.print("not counted: " + "; ".join(fl["not_counted"]))


def _print_compare(res: dict[str, Any], out: Any) -> None:
    from rich.table import Table

    inp = res["input"]
    t = Table(title=f"MoG-EL overhead, {res['family']} ({res['config']}) at {inp['height']}x{inp['width']} "
                    f"on {res['device']['device']}")
    for col in ("variant", "arch GFLOPs", "exec GFLOPs", "params (M)", "end-to-end s", "network s"):
        t.add_column(col, justify="left" if col == "variant" else "right")
    for v in res["variants"]:
        t.add_row(v["variant"], _f(v["flops"]["architecture"]["gflops"], "{:.2f}"),
                  _f(v["flops"]["executed"]["gflops"], "{:.2f}"), _f(v["model"]["params_m"], "{:.4f}"),
                  _f(v["latency"]["end_to_end"]["median_s"], "{:.4f}"),
                  _f(v["latency"]["network"]["median_s"], "{:.4f}"))
    out.print(t)
    o = Table(title="overhead over 'no heads' (ours) vs the paper")
    for col in ("", "+GFLOPs", "on GFLOPs", "+%", "+M params", "+s (end to end)", "s (heads+moments)"):
        o.add_column(col, justify="left" if not col else "right")
    for r in res["overhead"]:
        o.add_row(r["variant"], _f(r["gflops"], "{:.2f}"), _f(r["baseline_gflops"], "{:.1f}"),
                  _f(r["percent"], "{:.2f}"), _f(r["params_m"], "{:.3f}"), _f(r["seconds"], "{:.4f}"),
                  _f(r["heads_seconds"], "{:.4f}"))
    p = res["paper"]
    o.add_row("paper", f"{p['gflops']:.2f}", f"{p['baseline_gflops']:.0f}", f"{p['percent']:.2f}",
              f"{p['params_m']:.2f}", f"{p['seconds']:.2f}", "-")
    out.print(o)
    out.print(res["note"])


def _print_sweep(res: dict[str, Any], out: Any) -> None:
    from rich.table import Table

    t = Table(title=f"cost against image size: {res['model']['name']} on {res['device']['device']}")
    for col in ("HxW", "MP", "arch GFLOPs", "exec GFLOPs", "x FLOPs", "median s", "x time", "x pixels",
                "peak MiB", "MP/s", "GFLOP/s"):
        t.add_column(col, justify="right")
    for r in res["rows"]:
        t.add_row(f"{r['height']}x{r['width']}", f"{r['megapixels']:.3f}", _f(r["gflops"], "{:.2f}"),
                  _f(r["executed_gflops"], "{:.2f}"),
                  _f(r["gflops_ratio"], "{:.2f}"), _f(r["latency_median_s"], "{:.4f}"),
                  _f(r["latency_ratio"], "{:.2f}"), f"{r['pixels_ratio']:.2f}",
                  _f(r["peak_memory_mib"], "{:.0f}"),
                  _f(r["megapixels_per_s"], "{:.3f}"), _f(r["gflops_per_s"], "{:.1f}"))
    out.print(t)


def profile(
    weights: str = typer.Option("default", "--weights", help="Weights: a registered name, a checkpoint path, "
                                "or 'sgbm'."),
    arch: str = typer.Option(None, "--arch", help="Profile an untrained registry architecture instead of "
                             "weights (see 'stereo-unc weights list'); cost does not depend on the weights."),
    k: int = typer.Option(None, "--k", help="MoG components of the --arch model (default: the "
                          "architecture's)."),
    no_heads: bool = typer.Option(False, "--no-heads", help="--arch model without MoG-EL heads."),
    sizes: list[str] = typer.Option([], "--size", help="Synthetic input of HxW pixels (repeatable); "
                                    "default 384x1248."),
    pair: tuple[str, str] = typer.Option(None, "--pair", help="A real rectified pair: LEFT RIGHT."),
    downsample: int = typer.Option(None, "--downsample", help="STTR attention stride (STTR models only)."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or auto."),
    threads: int = typer.Option(None, "--threads", help="CPU threads for torch and OpenCV."),
    repeats: int = typer.Option(5, "--repeats", help="Timed runs after the warm-up (0: FLOPs and parameters "
                                "only)."),
    warmup: int = typer.Option(1, "--warmup", help="Untimed runs first."),
    max_disp: int = typer.Option(None, "--max-disp", help="Disparity range (px); default 192 for synthetic "
                                 "input (at most W/2), a coarse estimate for --pair."),
    compare_mog: bool = typer.Option(False, "--compare-mog", help="Same backbone without heads, with K=1 and "
                                     "K=20: the overhead table next to the paper's."),
    sweep: bool = typer.Option(False, "--sweep", help="Cost against image size over the --size values "
                               "(default 256x512, 384x768, 384x1248)."),
    plot: str = typer.Option(None, "--plot", help="With --sweep: write a PNG plot here (needs matplotlib)."),
    flops_on: str = typer.Option("auto", "--flops-on", help="Count the executed FLOPs on 'meta' (no "
                                 "compute; STTR), 'device', or 'auto' (meta for STTR)."),
    runtime: str = typer.Option("auto", "--runtime", help="Which runtime is timed: auto (the one predict "
                                "takes), torch or lite. FLOPs and parameters are the torch modules'. --sweep and "
                                "--compare-mog time torch."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --json file."),
    json_path: str = typer.Option(None, "--json", help=JSON_HELP),
) -> None:
    """What a model costs on this machine: FLOPs (the architecture's and those executed), parameters, latency and
    peak memory, per stage."""
    from stereo_unc import profiling as P
    from stereo_unc.cli.common import console, err_console
    from stereo_unc.errors import OptionError

    check_json_target(json_path, overwrite)
    has_pair = pair is not None and pair[0] is not None
    if has_pair and sizes:
        raise OptionError("give --size or --pair, not both")
    if compare_mog and sweep:
        raise OptionError("--compare-mog and --sweep cannot be combined")
    if plot and not sweep:
        raise OptionError("--plot works with --sweep only")
    if (k is not None or no_heads) and arch is None:
        raise OptionError("--k and --no-heads apply to --arch models only")
    if k is not None and no_heads:
        raise OptionError("give --k or --no-heads, not both")
    if arch is not None and weights != "default":
        raise OptionError("give --weights or --arch, not both")
    if flops_on not in ("auto", "meta", "device"):
        raise OptionError(f"--flops-on must be auto, meta or device, got {flops_on!r}")
    if runtime not in ("auto", "torch", "lite"):
        raise OptionError(f"--runtime must be auto, torch or lite, got {runtime!r}")
    if runtime == "lite" and (sweep or compare_mog):
        raise OptionError("--sweep and --compare-mog time the torch modules: use --runtime auto or torch")
    if has_pair and sweep:
        raise OptionError("--sweep profiles synthetic sizes: use --size, not --pair")
    parsed = [P.parse_size(s) for s in sizes]
    heads: int | None | str = None if no_heads else (k if k is not None else "default")
    out = err_console if json_path == "-" else console
    common: dict[str, Any] = {"downsample": downsample, "device": device, "threads": threads,
                              "repeats": repeats, "warmup": warmup, "max_disp": max_disp,
                              "flops_device": flops_on}
    result: Any
    if sweep:
        result = P.sweep(weights, arch=arch, heads=heads,
                         sizes=parsed or ((256, 512), (384, 768), (384, 1248)), **common)
        _print_sweep(result, out)
        if plot:
            P.plot_sweep(result, plot)
            out.print(f"wrote {plot}")
    elif compare_mog:
        results = []
        for size in (parsed or [None]) if not has_pair else [None]:
            res = P.compare_mog(weights, arch=arch, size=size, pair=pair if has_pair else None, **common)
            _print_compare(res, out)
            results.append(res)
        result = results[0] if len(results) == 1 else results
    else:
        results = []
        for size in (parsed or [None]) if not has_pair else [None]:
            rec = P.profile_model(weights, arch=arch, heads=heads, size=size, pair=pair if has_pair else None,
                                  runtime=runtime, **common)
            _print_profile(rec, out)
            results.append(rec)
        result = results[0] if len(results) == 1 else results
    emit_json(result, json_path, overwrite)
    if json_path and json_path != "-":
        print(f"wrote {json_path}", file=sys.stderr)


def register(app: typer.Typer) -> None:
    app.command("profile")(profile)
