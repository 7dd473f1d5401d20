"""What benchmarks/denoise_sweep.py and benchmarks/view_match_sweep.py share: the real-dev train scenes they sweep,
their rows (one JSON line per scene and condition, written to a temporary file and renamed into place at the end,
never over an existing file without ``--overwrite``), the merge of several row files, and the command line."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: a row counts against a variant when its EPE exceeds SGBM's by more than this factor (the issue's per-scene bar)
WORSE = 1.10


def arguments(doc: str, corrupt: str, thresholds: str) -> argparse.ArgumentParser:
    """The sweeps' shared command line (``--out`` is required unless ``--summarise`` is given)."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "data" / "real-dev"))
    ap.add_argument("--corrupt", default=corrupt)
    ap.add_argument("--scenes", type=int, default=None, help="only N train scenes, evenly spaced")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None)
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    ap.add_argument("--summarise", nargs="+", default=None)
    ap.add_argument("--thresholds", default=thresholds)
    return ap


def train_scenes(root: str, n: int | None) -> list[Any]:
    """The real-dev train scenes (stereo_unc.training.realdev.split), or ``n`` of them evenly spaced."""
    from stereo_unc.training.realdev import split

    scenes = split(root)["train"]
    return scenes[:: max(1, len(scenes) // n)][:n] if n else scenes


@contextmanager
def row_writer(path: str, overwrite: bool) -> Iterator[Callable[[dict[str, Any]], None]]:
    """A function that writes one row (a JSON line, flushed) and echoes it rounded; the file appears at ``path``
    only when the sweep ends without an error (stereo_unc.io.atomic.atomic_path)."""
    from stereo_unc.io.atomic import atomic_path

    with atomic_path(path, overwrite=overwrite) as tmp, open(tmp, "w") as f:
        def write(row: dict[str, Any]) -> None:
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)

        yield write


def load_rows(paths: list[str]) -> list[dict[str, Any]]:
    """The rows of several files, merged by (scene, condition) (predictions are deterministic, so runs of other
    variants on the same rows add columns)."""
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    for p in paths:
        with open(p) as f:
            for line in f:
                r = json.loads(line)
                rows.setdefault((r["name"], r["cond"]), {}).update(r)
    return list(rows.values())


def dispatch(ap: argparse.ArgumentParser, a: argparse.Namespace, summarise: Callable[[list[str], list[float]], str],
             sweep: Callable[[argparse.Namespace], None]) -> None:
    """Print ``summarise(--summarise files, --thresholds)`` when summarising, else ``sweep(a)`` (``--out`` needed)."""
    if a.summarise:
        print(summarise(a.summarise, [float(x) for x in a.thresholds.split(",")]))
        return
    if not a.out:
        ap.error("--out is needed to sweep")
    sweep(a)


def run(main: Callable[[], None]) -> None:
    """``main()``, with the package's own errors (an existing ``--out``, a bad corruption spec, a missing scene)
    reported in one line and a non-zero exit instead of a traceback."""
    from stereo_unc.errors import StereoUncError

    try:
        main()
    except StereoUncError as err:
        raise SystemExit(f"error: {err}") from None
