"""``stereo-unc adapt``: fit the default to the user's own pairs (with GT: the refinement U-Net, the cue head and the
calibration; without: the cue head) and report, on pairs held out from the fit, whether it beats the default
(stereo_unc.training.adapt)."""

from __future__ import annotations

from typing import Any

import typer

from stereo_unc.cli.common import JSON_HELP, check_json_target, emit_json

DATASET_HELP = ("Layout of the pairs, as eval reads them: kitti2015, kitti2012, middlebury2014, middlebury2006, "
                "middlebury2005, middlebury2003, middlebury2001, eth3d, sceneflow or generic (--left/--right/--gt).")


def _fmt(v: Any, key: str) -> str:
    if v is None:
        return "-"
    if key.startswith("cov"):
        return f"{100 * v:.1f}"
    return f"{v:.3f}" if key in ("EPE", "EPE_mean", "spearman", "ause_epe") else f"{v:.2f}"


def report_table(report: dict[str, Any]) -> Any:
    """The held-out comparison as a rich table (base vs adapted, one column per metric)."""
    from rich.table import Table

    from stereo_unc.training.adapt import ROW_KEYS
    from stereo_unc.training.adapt_selfsup import SELF_KEYS

    if report.get("mode") == "self-supervised":
        t = Table(title=f"held-out pairs ({len(report['held_out'])}), no GT: base vs adapted")
        t.add_column("weights", no_wrap=True)
        for h in ("reconstruction error (grey levels)", "census cost", "left-right consistent %",
                  "match inside %"):
            t.add_column(h, justify="right")
        for label in ("base", "adapted"):
            s = report[label]["summary"]
            t.add_row(label, *[f"{s[k]:.4f}" if k == "census" else f"{s[k]:.2f}" for k in SELF_KEYS])
        return t
    heads = {"EPE": "EPE px", "bad-1": "bad-1 %", "bad-2": "bad-2 %", "bad-3": "bad-3 %", "D1": "D1 %",
             "EPE_mean": "EPE mean", "bad-3_mean": "bad-3 mean", "spearman": "Spearman", "ause_epe": "AUSE",
             "cov68": "cov68 %", "cov95": "cov95 %"}
    t = Table(title=f"held-out pairs ({len(report['held_out'])}): base vs adapted")
    t.add_column("weights", no_wrap=True)
    for k in ROW_KEYS:
        t.add_column(heads[k], justify="right")
    for label, key in (("base", "base"), ("adapted", "adapted")):
        s = report[key]["summary"]
        t.add_row(label, *[_fmt(s[k], k) for k in ROW_KEYS])
    return t


def adapt_cmd(
    dataset: str = typer.Option(..., "--dataset", help=DATASET_HELP),
    root: str = typer.Option(None, "--root", help="The dataset's top folder."),
    resolution: str = typer.Option(None, "--resolution", help="Middlebury 2014: F/H/Q; 2005/2006: third/half/full."),
    left: str = typer.Option(None, "--left", help="generic: glob of left images (relative to --root if given)."),
    right: str = typer.Option(None, "--right", help="generic: glob of right images."),
    gt: str = typer.Option(None, "--gt", help="generic: glob of GT disparities (PFM, KITTI PNG, Middlebury PNG)."),
    gt_format: str = typer.Option(None, "--gt-format", help="generic: auto, pfm, kitti or middlebury."),
    gt_scale: float = typer.Option(None, "--gt-scale", help="generic / Middlebury 2001-2003: GT disparity scale."),
    out: str = typer.Option(..., "-o", "--out", help="Adapted weights file to write (e.g. my-camera.pt); its record "
                            "goes beside it (my-camera.toml)."),
    minutes: float = typer.Option(20.0, "--minutes", help="Time for caching + fitting (the report comes after)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the fit."),
    val: str = typer.Option(None, "--val", help="Comma-separated names of the pairs to hold out (default: every "
                            "--val-every-th pair)."),
    val_every: int = typer.Option(4, "--val-every", help="Hold out every N-th pair (index % N == N - 1)."),
    base: str = typer.Option("default", "--base", help="Weights to adapt (a name or a path; needs a cue head)."),
    threads: int = typer.Option(None, "--threads", help="CPU threads for torch and OpenCV (default: all the CPUs "
                                "this process may use)."),
    json_path: str = typer.Option(None, "--json", help=JSON_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing -o (and its record, --json)."),
    fresh: bool = typer.Option(False, "--fresh", help="Discard the saved state beside -o and start over."),
    keep_state: bool = typer.Option(False, "--keep-state", help="Keep OUT.adapt/ (caches, checkpoint) after a write."),
    no_gt: bool = typer.Option(False, "--no-gt", help="Adapt without reading any GT, even where the layout has it "
                               "(self-supervised: the census cost of the left view against the right one; the base "
                               "calibration is kept). Pairs without any GT are adapted this way anyway."),
    no_refine: bool = typer.Option(False, "--no-refine", help="With GT: refit only the cue head and the calibration "
                                   "(by default the refinement U-Net is fine-tuned first, on half the time)."),
) -> None:
    """Fit the model to your camera: with GT fine-tune the refinement and refit the cue head and the calibration
    (without GT: the cue head) on your pairs, report default vs adapted on held-out pairs, and write the adapted
    weights only when they are not worse."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from stereo_unc.errors import OptionError
    from stereo_unc.evaluation.dataset_spec import DatasetSpec, open_samples
    from stereo_unc.training.adapt import AdaptConfig, adapt, split_pairs, uses_gt

    spec = DatasetSpec(dataset, root, resolution=resolution, left=left, right=right, gt=gt, gt_format=gt_format,
                       gt_scale=gt_scale)
    key = spec.dataset
    check_json_target(json_path, overwrite)
    if threads is None:
        from stereo_unc.classical.parallel import available_cpus

        threads = available_cpus()
    if threads < 1:
        raise OptionError(f"--threads must be >= 1, got {threads}")
    samples = open_samples(spec)
    names = tuple(v.strip() for v in (val or "").split(",") if v.strip())
    cfg = AdaptConfig(minutes=minutes, seed=seed, val_every=val_every, val=names, base=base, threads=threads,
                      gt="off" if no_gt else "auto", refine=not no_refine)
    split_pairs([s.name for s in samples], val_every, names)  # too few pairs / bad --val: refused before any work
    uses_gt(samples, cfg.gt)  # a mix of pairs with and without GT: refused before any work
    con = Console(stderr=True)
    source = {"dataset": key, "root": root, "pairs": len(samples),
              **{k: v for k, v in (("left", left), ("right", right), ("gt", gt), ("resolution", resolution)) if v}}
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed:.0f}/{task.total:.0f}"),
                  TimeElapsedColumn(), console=con, transient=True) as bar:
        tasks: dict[str, Any] = {}

        def progress(stage: str, done: float, total: float) -> None:
            if stage not in tasks:
                label = {"cache": "caching pairs", "fit": "fitting the cue head (s)",
                         "refine": "fine-tuning the refinement (s)"}.get(stage, stage)
                tasks[stage] = bar.add_task(label, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        res = adapt(samples, out, cfg, key, overwrite=overwrite, fresh=fresh, keep_state=keep_state,
                    progress=progress, log=lambda m: con.print(m, style="dim", markup=False, highlight=False),
                    source=source)
    rep = res.report
    quiet = json_path == "-"
    import sys

    tty = (sys.stderr if quiet else sys.stdout).isatty()
    view = Console(stderr=quiet, width=None if tty else 200)
    view.print(report_table(rep))
    view.print(rep["verdict"], markup=False, highlight=False)
    if res.written:
        view.print(f"wrote {res.out} (sha256 {res.sha256[:12]}...) and its record {res.record}; use it with "
                   f"--weights {res.out}", markup=False, highlight=False)
    else:
        view.print(f"not written: {out} is left as it was (the candidate is kept in {res.info['candidate']})",
                   markup=False, highlight=False)
    emit_json({**rep, "written": res.written, "out": str(res.out), "sha256": res.sha256}, json_path, overwrite)
    if not res.written:
        raise typer.Exit(10)


def register(app: typer.Typer) -> None:
    app.command("adapt")(adapt_cmd)
