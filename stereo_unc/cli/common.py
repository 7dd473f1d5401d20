"""Shared CLI plumbing: one-line errors, --json output, consoles.

``console`` and ``err_console`` (rich consoles on stdout / stderr) are created on first use, so that importing
this module (every command does) does not import rich.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from stereo_unc.errors import OutputExistsError

if TYPE_CHECKING:
    from rich.console import Console

    console: Console
    err_console: Console

JSON_HELP = "Write the machine-readable result to this path ('-' for stdout)."


def __getattr__(name: str) -> Any:
    """``console`` / ``err_console``: made (and rich imported) when a command first uses one."""
    if name in ("console", "err_console"):
        from rich.console import Console

        globals()["console"] = globals().get("console") or Console(stderr=False)
        globals()["err_console"] = globals().get("err_console") or Console(stderr=True)
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def dumps(obj: Any) -> str:
    """``obj`` as indented JSON (numpy values and paths converted, NaN / Infinity allowed)."""
    from stereo_unc.io.writers import json_default

    return json.dumps(obj, indent=2, default=json_default, allow_nan=True)


def check_json_target(path: str | None, overwrite: bool = False) -> None:
    """Refuse an existing --json file before any work (unless --overwrite)."""
    if path and path != "-" and Path(path).exists() and not overwrite:
        raise OutputExistsError(f"--json output {path} exists (use --overwrite to replace it)")


def emit_json(obj: Any, path: str | None, overwrite: bool = False) -> None:
    """Write ``obj`` as JSON to ``path`` (atomically), or to stdout for '-'; nothing when path is None."""
    if not path:
        return
    text = dumps(obj) + "\n"
    if path == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    from stereo_unc.io.atomic import atomic_write_text

    atomic_write_text(path, text, overwrite=overwrite)


def quiet_for_json(path: str | None) -> bool:
    """Human output goes to stderr-less silence when JSON goes to stdout."""
    return path == "-"
