"""``stereo-unc synth preview|pool``: look at (and pre-generate) the synthetic training data."""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from stereo_unc.cli.common import JSON_HELP, emit_json, err_console

if TYPE_CHECKING:
    from stereo_unc.data.synthetic import SynthConfig

SET_HELP = "Renderer option FIELD=VALUE (any SynthConfig field, e.g. p_ground=1.0 for road scenes); repeatable."


def synth_config(sets: list[str] | None, **base: object) -> SynthConfig:
    """A validated :class:`SynthConfig` from keyword defaults and ``FIELD=VALUE`` overrides."""
    from stereo_unc.data.synthetic import SynthConfig
    from stereo_unc.errors import OptionError
    from stereo_unc.training.config import parse_assignments

    fields = {**base, **parse_assignments(sets)}
    try:
        cfg = SynthConfig.from_dict(fields)
    except TypeError as e:
        raise OptionError(f"bad renderer option: {e}") from e
    cfg.validate()
    return cfg


synth_app = typer.Typer(help="The procedural training-data renderer.", no_args_is_help=True, rich_markup_mode=None)


@synth_app.command("preview")
def preview(
    out: Path = typer.Option(..., "-o", "--out", help="PNG file to write."),
    n: int = typer.Option(8, "--n", help="Number of pairs."),
    seed: int = typer.Option(0, "--seed", help="First seed."),
    height: int = typer.Option(256, "--height", help="Pair height."),
    width: int = typer.Option(512, "--width", help="Pair width."),
    max_disp: float = typer.Option(160.0, "--max-disp", help="Largest disparity."),
    sets: list[str] = typer.Option(None, "--set", help=SET_HELP),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing file."),
    json_path: str = typer.Option(None, "--json", help=JSON_HELP),
) -> None:
    """Render N pairs into a grid (left | right | disparity | occlusion) and report pairs/s."""
    from stereo_unc.data.synthetic import preview_grid, render_pair
    from stereo_unc.errors import OptionError
    from stereo_unc.io.images import write_png

    if n < 1:
        raise OptionError(f"--n must be >= 1, got {n}")
    cfg = synth_config(sets, height=height, width=width, max_disp=max_disp)
    t = time.perf_counter()
    samples = [render_pair(seed + i, cfg) for i in range(n)]
    dt = time.perf_counter() - t
    write_png(out, preview_grid(samples), overwrite=overwrite)
    res = {"file": str(out), "pairs": n, "seconds": dt, "pairs_per_s": n / dt, "size": [width, height]}
    emit_json(res, json_path)
    if json_path != "-":
        err_console.print(f"wrote {out}: {n} pairs, {n / dt:.1f} pairs/s", markup=False)


@synth_app.command("pool")
def pool(
    out: Path = typer.Option(..., "-o", "--out", help="Pool directory."),
    n: int = typer.Option(..., "--n", help="Number of pairs."),
    seed: int = typer.Option(0, "--seed", help="First seed."),
    workers: int = typer.Option(1, "--workers", help="Processes."),
    sets: list[str] = typer.Option(None, "--set", help=SET_HELP),
    json_path: str = typer.Option(None, "--json", help=JSON_HELP),
) -> None:
    """Pre-generate a pool of pairs (npz) so rendering does not compete with training."""
    from stereo_unc.data.synthetic import save_pool

    t = time.perf_counter()
    files = save_pool(out, n, cfg=synth_config(sets), seed0=seed, workers=workers)
    emit_json({"dir": str(out), "pairs": len(files), "seconds": time.perf_counter() - t}, json_path)


def register(app: typer.Typer) -> None:
    app.add_typer(synth_app, name="synth")
