"""The ``--json`` / ``--md`` / ``--overwrite`` outputs of the benchmark scripts: declared once, refused before any
work when they exist (without ``--overwrite``), written atomically at the end."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def add_output_args(ap: argparse.ArgumentParser) -> None:
    """``--json PATH``, ``--md PATH`` and ``--overwrite``."""
    ap.add_argument("--json", default=None, help="write the full result here as JSON")
    ap.add_argument("--md", default=None, help="write the tables here as markdown")
    ap.add_argument("--overwrite", action="store_true", help="replace existing --json / --md files")


def check_outputs(a: argparse.Namespace) -> None:
    """Stop (one line) before any work when an output exists and ``--overwrite`` is not given."""
    for out in (a.json, a.md):
        if out and Path(out).exists() and not a.overwrite:
            raise SystemExit(f"error: {out} exists; pass --overwrite to replace it")


def write_outputs(a: argparse.Namespace, result: Any, text: str) -> None:
    """``result`` to ``--json`` and ``text`` to ``--md``, each atomically."""
    from stereo_unc.io.atomic import atomic_write_text

    if a.json:
        atomic_write_text(a.json, json.dumps(result, indent=1) + "\n", overwrite=a.overwrite)
    if a.md:
        atomic_write_text(a.md, text if text.endswith("\n") else text + "\n", overwrite=a.overwrite)
