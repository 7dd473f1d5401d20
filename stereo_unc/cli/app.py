"""The ``stereo-unc`` command line: a thin Typer layer over importable functions.

Errors a user can cause are :class:`stereo_unc.errors.StereoUncError`: printed as one line on stderr, exit code
per kind (table in the README and stereo_unc/errors.py). Tracebacks only with ``--debug``.

Start-up is kept short: only the module of the command being run is imported (all of them for ``--help`` or an
unknown command), and the heavy libraries (torch, OpenCV, rich) are imported by the commands themselves. Before
anything else, :func:`tune_malloc` sets glibc's allocator up for large tensors.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

import typer

try:  # Typer >= 0.20 vendors click as typer._click; older versions use click itself
    from typer import _click as click  # type: ignore[attr-defined]
except ImportError:  # pragma: no cover
    import click  # type: ignore[no-redef]

from stereo_unc import __version__
from stereo_unc.errors import StereoUncError

app = typer.Typer(
    name="stereo-unc",
    help="Dense stereo disparity with per-pixel uncertainty (mixture-of-Gaussian evidential learning).",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

_DEBUG = {"on": False}

#: Set to ``default`` to keep glibc's own allocator settings (see :func:`tune_malloc`).
MALLOC_ENV = "STEREO_UNC_MALLOC"
#: Allocations below this many bytes come from the heap, not from their own mmap (glibc ``M_MMAP_THRESHOLD``).
MMAP_THRESHOLD = 1 << 30
#: Free memory at the top of the heap is returned to the kernel only above this (glibc ``M_TRIM_THRESHOLD``);
#: -1: never (mallopt(3): "disables trimming completely"), so the next image's (or band's) tensors reuse it.
TRIM_THRESHOLD = -1
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameter numbers (malloc.h)
#: What :func:`tune_malloc` set in this process: {"M_MMAP_THRESHOLD": bytes, "M_TRIM_THRESHOLD": bytes}.
MALLOC_TUNING: dict[str, int] = {}


def tune_malloc() -> dict[str, int]:
    """Keep large freed blocks inside the process (glibc only; called first by :func:`main`).

    glibc serves every allocation above ``M_MMAP_THRESHOLD`` (128 KB, raised dynamically to at most 32 MB) with
    its own ``mmap`` and gives it back with ``munmap`` when it is freed, and trims the heap top above
    ``M_TRIM_THRESHOLD``. PyTorch on CPU allocates and frees tensors of tens to hundreds of MB in every layer, so
    every one of them was fresh memory: a page fault and a kernel page-zeroing per 4 KB page (1.2 million faults
    for one 741x497 prediction, 62 million and more system than user time at 2964x1988). Both thresholds are
    set with ``mallopt`` (:data:`MMAP_THRESHOLD` 1 GB; :data:`TRIM_THRESHOLD` never), so freed tensors are
    reused from the heap, also from one band of a tiled image to the next (2964x1988 with the default, 4 bands, 2
    threads: 0.87 M minor faults and system time 5 % of user time, against 14.4 M and 37 % for the previous code,
    which mapped each band's large blocks afresh, in the same benchmarks/predict_fullres.py run). The price is
    peak memory: holes between live blocks do not always fit the next tensor, so the heap ends up larger than the
    most memory in use at once (measured +40 % for one 741x497 prediction), which the memory plan of tiled images
    allows for (stereo_unc.inference.run.KEPT_HEAP_SLACK). ``mallopt`` acts on the
    running process (the ``MALLOC_*_`` environment variables are read only at process start). A threshold the user set
    (``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_`` or ``GLIBC_TUNABLES``) is left alone, and
    ``STEREO_UNC_MALLOC=default`` turns this off. The Python API does not call it (it would change the
    allocator of the caller's process); call it first thing to get the same behaviour.

    Returns (and records in :data:`MALLOC_TUNING`) what was set; empty when nothing was (not glibc, turned off).
    """
    if os.environ.get(MALLOC_ENV, "").strip().lower() == "default":
        return {}
    try:
        import ctypes

        ctypes.CDLL(None).gnu_get_libc_version  # noqa: B018 - glibc only: other C libraries' mallopt differ
    except (OSError, AttributeError):
        return {}
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    done: dict[str, int] = {}
    for name, param, value, env, tunable in (
            ("M_MMAP_THRESHOLD", _M_MMAP_THRESHOLD, MMAP_THRESHOLD, "MALLOC_MMAP_THRESHOLD_", "mmap_threshold"),
            ("M_TRIM_THRESHOLD", _M_TRIM_THRESHOLD, TRIM_THRESHOLD, "MALLOC_TRIM_THRESHOLD_", "trim_threshold")):
        if env in os.environ or f"glibc.malloc.{tunable}" in tunables:
            continue
        if _mallopt(param, value):
            done[name] = value
    MALLOC_TUNING.update(done)
    return done


def _version(value: bool) -> None:
    if value:
        typer.echo(f"stereo-unc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
    debug: bool = typer.Option(False, "--debug", help="Show full tracebacks on errors."),
) -> None:
    """stereo-unc: disparity + aleatoric / epistemic uncertainty + mixture-component maps."""
    _DEBUG["on"] = debug


def _mallopt(param: int, value: int) -> bool:
    import ctypes

    try:
        fn = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    fn.argtypes, fn.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return fn(param, value) == 1


def prefault_heap(nbytes: int) -> Callable[[], None]:
    """Touch ``nbytes`` of fresh heap on a background thread; the returned function waits for it and frees them.

    A first prediction's tensors land on fresh memory: every 4 KB page a page fault and a kernel page-zeroing
    (about 200 000 faults, 0.4-0.9 s of CPU, for the default at 741x497), paid while the network runs. The CLI
    knows the image size before it imports torch (1-1.5 s on one core, the other idle), so :mod:`predict`
    allocates the memory the prediction will need first (``malloc``, heap: below :data:`MMAP_THRESHOLD`) and lets
    a thread write it (``memset`` releases the GIL) meanwhile; once freed, it stays resident at the top of the heap
    (below :data:`TRIM_THRESHOLD`) and the network's tensors reuse it without faults. The same work, on the idle
    core. Does nothing (returns a no-op) unless :func:`tune_malloc` is in force, or for ``nbytes`` <= 0."""
    def nothing() -> None:
        return None

    trim = MALLOC_TUNING.get("M_TRIM_THRESHOLD", 0)  # -1: never trimmed
    if nbytes <= 0 or MALLOC_TUNING.get("M_MMAP_THRESHOLD", 0) <= nbytes or 0 <= trim <= nbytes:
        return nothing
    import ctypes
    import threading

    libc = ctypes.CDLL(None)
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.restype, libc.free.argtypes = None, [ctypes.c_void_p]
    ptr = libc.malloc(nbytes)
    if not ptr:
        return nothing
    worker = threading.Thread(target=ctypes.memset, args=(ptr, 0, nbytes), name="stereo-unc-prefault", daemon=True)
    worker.start()
    state = {"ptr": ptr}

    def finish() -> None:
        worker.join()
        if state["ptr"]:
            libc.free(state["ptr"])
            state["ptr"] = None

    return finish


#: command name -> the module (stereo_unc.cli.<module>) that registers it, in --help order
COMMANDS = {"predict": "predict", "weights": "weights_cmd", "train": "train", "synth": "synth", "eval": "eval_cmd",
            "profile": "profile_cmd"}
_REGISTERED: set[str] = set()


def _register(args: list[str] | None = None) -> None:
    """Register the command named in ``args`` (the first word that is not an option), or every command when
    there is none or it is not known (``--help``, a typo: click then lists or suggests them all)."""
    import importlib

    first = next((a for a in (args or []) if not a.startswith("-")), None)
    names = [first] if first in COMMANDS else list(COMMANDS)
    for name in names:
        module = COMMANDS[name]
        if module not in _REGISTERED:
            importlib.import_module(f"stereo_unc.cli.{module}").register(app)
            _REGISTERED.add(module)
    order = {n: i for i, n in enumerate(COMMANDS)}  # --help lists them in this order, whatever ran first
    app.registered_commands.sort(key=lambda c: order.get(c.name or "", len(order)))
    app.registered_groups.sort(key=lambda g: order.get(g.name or "", len(order)))


#: Set to 0 to let the interpreter tear down normally after ``predict`` (see :func:`main`).
FAST_EXIT_ENV = "STEREO_UNC_FAST_EXIT"
#: Commands after which the console script ends the process at once (:func:`main`).
FAST_EXIT_COMMANDS = ("predict",)


#: Commands whose start-up runs with the cyclic garbage collector paused (:func:`quiet_gc`).
QUIET_GC_COMMANDS = ("predict",)


def quiet_gc() -> None:
    """Pause the cyclic garbage collector while a command imports torch and loads its weights.

    ``import torch`` creates about a million Python objects; the collections that their allocation triggers
    (two full ones and hundreds of young ones, each walking every live object) cost 0.1-0.4 s of a 3 s cold
    ``predict``, and one more full collection, 0.1 s, hit whichever import came next. :func:`settle_gc` then
    freezes what exists (``gc.freeze``: later collections skip those long-lived objects, and the little cyclic
    garbage that imports leave stays with them) and turns the collector back on, so a long folder run collects
    as usual. Only the console script does this (:func:`main` with ``argv`` None)."""
    import gc

    gc.disable()


def settle_gc() -> None:
    """End :func:`quiet_gc`: move every object alive now to the permanent generation and re-enable the collector
    (idempotent; a no-op when the collector is already on)."""
    import gc

    if not gc.isenabled():
        gc.freeze()
        gc.enable()


def main(argv: list[str] | None = None) -> None:
    """Entry point: run the app, turn user errors into one line and an exit code.

    Run as the console script (``argv`` None) for a command of :data:`FAST_EXIT_COMMANDS`, the process ends with
    ``os._exit`` once the command is done and its output flushed (atexit handlers run first): the interpreter's
    teardown of torch and its modules took 0.2-0.7 s of a 3 s ``predict``, and every file is already written,
    fsynced and renamed by then. ``STEREO_UNC_FAST_EXIT=0`` turns this off; in-process calls never exit."""
    args = sys.argv[1:] if argv is None else argv
    first = next((a for a in args if not a.startswith("-")), None)
    if argv is None and first in QUIET_GC_COMMANDS:
        quiet_gc()
    if argv is not None or first not in FAST_EXIT_COMMANDS or os.environ.get(FAST_EXIT_ENV, "1").strip() == "0":
        _main(args)
        return
    try:
        _main(args)
        code = 0
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            code = int(e.code or 0)
        else:  # sys.exit("message"): printed to stderr, exit status 1, as the interpreter does
            print(e.code, file=sys.stderr)
            code = 1
    _fast_exit(code)


def _fast_exit(code: int) -> None:
    """Run the atexit handlers, flush stdout / stderr and end the process without the interpreter's teardown."""
    import atexit

    try:
        atexit._run_exitfuncs()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)


def _main(args: list[str]) -> None:
    tune_malloc()
    _register(args)
    debug = "--debug" in args or os.environ.get("STEREO_UNC_DEBUG") == "1"
    try:
        rv = app(args=args, prog_name="stereo-unc", standalone_mode=False)
    except StereoUncError as e:
        if debug:
            raise
        print(f"stereo-unc: error: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort:
        print("stereo-unc: interrupted", file=sys.stderr)
        sys.exit(130)
    except KeyboardInterrupt:
        print("stereo-unc: interrupted", file=sys.stderr)
        sys.exit(130)
    except click.exceptions.ClickException as e:
        if debug:
            raise
        msg = " ".join(e.format_message().split())
        print(f"stereo-unc: error: {msg} (see --help)", file=sys.stderr)
        sys.exit(2)
    except MemoryError:
        if debug:
            raise
        print("stereo-unc: error: out of memory (try --scale, --max-memory or a smaller --tile)", file=sys.stderr)
        sys.exit(8)
    except OSError as e:
        if debug:
            raise
        import errno

        code = 8 if e.errno == errno.ENOSPC else 6
        print(f"stereo-unc: error: {e.strerror or e} ({e.filename or ''})", file=sys.stderr)
        sys.exit(code)
    except Exception as e:  # noqa: BLE001 - a bug: one line, exit 1, traceback with --debug
        if debug:
            raise
        print(f"stereo-unc: internal error: {type(e).__name__}: {' '.join(str(e).split())} "
              "(rerun with --debug for a traceback, and please report it)", file=sys.stderr)
        sys.exit(1)
    # Typer (standalone_mode=False) turns Ctrl-C into Exit(130) and any Exit(n) into a *returned* n:
    # without this, an interrupted run exited 0.
    if isinstance(rv, int) and not isinstance(rv, bool) and rv != 0:
        if rv == 130:
            print("stereo-unc: interrupted", file=sys.stderr)
        sys.exit(rv)
