"""``stereo-unc train``: MoG-EL training, one process or under torchrun."""

from __future__ import annotations

import os
import shlex
import sys
from pathlib import Path

import typer

from stereo_unc.cli.common import JSON_HELP, check_json_target, emit_json, err_console


def train(
    config: str = typer.Option("hybrid-sgbm", "--config", help="TOML config file, or a bundled config name "
                               "(stereo_unc/configs/)."),
    run_dir: Path = typer.Option(..., "--run-dir", help="Checkpoints and logs; an existing run is resumed."),
    set_: list[str] = typer.Option([], "--set", help="Override a config value: section.key=value (repeatable)."),
    init_from: str = typer.Option(None, "--init-from", help="Initialise from weights (name or checkpoint)."),
    freeze: list[str] = typer.Option([], "--freeze", help="Freeze parameters with this name prefix (e.g. backbone)."),
    max_minutes: float = typer.Option(None, "--max-minutes", help="Stop (with a checkpoint) after this long."),
    max_steps: int = typer.Option(None, "--max-steps", help="Stop after this many more steps."),
    threads: int = typer.Option(None, "--threads", help="CPU threads per process."),
    device: str = typer.Option(None, "--device", help="cpu or cuda."),
    json_path: str = typer.Option(None, "--json", help=JSON_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --json file."),
) -> None:
    """Train a model with the MoG-EL loss; resumes exactly from RUN_DIR/last.pt."""
    from stereo_unc.training.config import load_config
    from stereo_unc.training.loop import train as run_training

    reports = os.environ.get("RANK", "0") == "0"  # under torchrun only rank 0 reports
    if reports:
        check_json_target(json_path, overwrite)  # refuse an existing --json before training, not after
    overrides = list(set_)
    if init_from:
        overrides.append(f'init.from="{init_from}"')
    if freeze:
        overrides.append("init.freeze=[" + ",".join(f'"{f}"' for f in freeze) + "]")
    if max_minutes is not None:
        overrides.append(f"run.max_minutes={max_minutes}")
    if max_steps is not None:
        overrides.append(f"run.max_steps={max_steps}")
    if threads is not None:
        overrides.append(f"run.threads={threads}")
    if device is not None:
        overrides.append(f'run.device="{device}"')
    cfg = load_config(config, overrides)
    command = " ".join(shlex.quote(a) for a in ["stereo-unc", *sys.argv[1:]])

    def log(msg: str) -> None:
        if json_path != "-":
            err_console.print(msg, markup=False, highlight=False)

    summary = run_training(cfg, run_dir, command=command, log=log)
    if reports:
        emit_json(summary, json_path, overwrite)
        if summary.get("interrupted"):
            print(f"stereo-unc: interrupted ({summary['interrupted']}) at step {summary['step']}; checkpoint "
                  f"{summary['checkpoint']} saved, the same command resumes", file=sys.stderr)
    if summary.get("interrupted"):
        raise SystemExit(130)  # typer.Exit(130) would add a second, generic "interrupted" line


def register(app: typer.Typer) -> None:
    app.command("train")(train)
