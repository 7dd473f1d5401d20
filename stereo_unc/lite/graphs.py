"""The lite runtime's ONNX graphs: where a weights record lists them (its ``[lite]`` table), their sha256 check,
and running one with OpenCV's DNN module (no torch).

A record's ``[lite]`` table (written by ``python -m stereo_unc.lite.export``)::

    [lite]
    source_sha256 = "..."   # the sha256 of the record's .pt the graphs were exported from
    opset = 17
    refine = { file = "NAME.refine.onnx", sha256 = "...", size_bytes = ... }
    unc = { ... }
    cue = { ... }
    [lite.config]           # the model's whole HybridConfig at export (the .pt's model_config)
    ...

The graphs' files are looked up where the record's own file is (stereo_unc/weights/, then a checkout's weights/;
for a record kept beside its weights file, as ``adapt`` writes them, that file's folder).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stereo_unc.cue_hybrid import member_names
from stereo_unc.errors import WeightsError
from stereo_unc.weights import WeightsNotInstalledError, WeightsRecord, _cached_hash, weights_dirs

#: the conv stacks of the default model, in the order the forward runs them (stereo_unc.lite.export)
GRAPHS = ("refine", "unc", "cue")


def graph_names(config: dict[str, Any]) -> tuple[str, ...]:
    """The graphs a model of this HybridConfig has: :data:`GRAPHS`, then its refinement ensemble members'
    (stereo_unc.cue_hybrid.member_names)."""
    n = config.get("members", 0)
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise WeightsError(f"members must be a non-negative integer, got {n!r}")
    return GRAPHS + member_names(n)
EXPORT_HINT = "python -m stereo_unc.lite.export"


@dataclass(frozen=True)
class GraphFile:
    name: str
    file: str
    sha256: str
    size_bytes: int


@dataclass(frozen=True)
class LiteSpec:
    """A record's ``[lite]`` table, checked for shape (not yet against the files)."""

    record: str
    source_sha256: str
    opset: int
    graphs: dict[str, GraphFile]
    config: dict[str, Any]


def _sha_ok(v: Any) -> bool:
    return isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdef" for c in v)


def lite_spec(record: WeightsRecord) -> LiteSpec | None:
    """The record's ``[lite]`` table, or None when it has none; a malformed table is a :class:`WeightsError`."""
    d = record.data.get("lite")
    if d is None:
        return None
    where = f"weights record {record.name!r}: [lite]"
    if not isinstance(d, dict):
        raise WeightsError(f"{where} must be a table")
    if not _sha_ok(d.get("source_sha256")):
        raise WeightsError(f"{where} source_sha256 must be 64 lower-case hex digits")
    opset = d.get("opset", 17)
    if not isinstance(opset, int) or isinstance(opset, bool):
        raise WeightsError(f"{where} opset must be an integer")
    cfg = d.get("config")
    if not isinstance(cfg, dict) or not cfg:
        raise WeightsError(f"{where} lacks its [lite.config] table (the model config at export)")
    graphs: dict[str, GraphFile] = {}
    for name in graph_names(cfg):
        g = d.get(name)
        if not isinstance(g, dict):
            raise WeightsError(f"{where} lacks the graph {name!r} (a table with file and sha256)")
        f, sha, size = g.get("file"), g.get("sha256"), g.get("size_bytes", 0)
        if not isinstance(f, str) or not f or "/" in f or "\\" in f or f in (".", ".."):
            raise WeightsError(f"{where}.{name} file must be a plain file name")
        if not _sha_ok(sha):
            raise WeightsError(f"{where}.{name} sha256 must be 64 lower-case hex digits")
        if not isinstance(size, int) or isinstance(size, bool) or size < 0:
            raise WeightsError(f"{where}.{name} size_bytes must be a non-negative integer")
        graphs[name] = GraphFile(name, f, sha, size)
    return LiteSpec(record.name, d["source_sha256"], opset, graphs, dict(cfg))


def graph_path(g: GraphFile, record: WeightsRecord | None = None) -> Path | None:
    """Where graph ``g``'s file is installed, or None: for a record kept beside its weights file (an adapted model,
    stereo_unc.record_sidecar) that file's folder, else the folders records' files are looked for in, in order."""
    where = getattr(record, "where", "")  # set on records read from beside their weights file
    for d in [Path(where).parent] if where else weights_dirs():
        if (d / g.file).is_file():
            return d / g.file
    return None


def verify_graphs(record: WeightsRecord, spec: LiteSpec) -> dict[str, Path]:
    """Each graph's installed path, after checking its sha256 (cached like the weights' own, by path, mtime and
    size) and that the graphs were exported from the record's current file: one-line :class:`WeightsError` on any
    mismatch, :class:`WeightsNotInstalledError` when a file is missing."""
    if spec.source_sha256 != record.sha256:
        raise WeightsError(f"lite graphs of {record.name!r} were exported from another weights file (sha256 "
                           f"{spec.source_sha256[:12]}..., the record's is {record.sha256[:12]}...): rerun "
                           f"{EXPORT_HINT} or use --runtime torch")
    out: dict[str, Path] = {}
    for name, g in spec.graphs.items():
        p = graph_path(g, record)
        if p is None:
            where = ", ".join(str(d) for d in weights_dirs())
            raise WeightsNotInstalledError(f"lite graph {g.file} of {record.name!r} is not installed (looked in "
                                           f"{where}): run {EXPORT_HINT} or use --runtime torch")
        _check_sha(p, g.sha256, f"lite graph {p}", record.name)
        out[name] = p
    for graph in {p.parent: p for p in out.values()}.values():  # one graph per folder the graphs lie in
        _check_weights_beside(record, graph)
    return out


def _check_weights_beside(record: WeightsRecord, graph: Path) -> None:
    """The graphs read their weights from the record's own file beside them (stereo_unc.lite.export.externalize):
    it must be there and match the record's sha256."""
    pt = graph.parent / record.file
    if not pt.is_file():
        raise WeightsNotInstalledError(f"lite graph {graph.name} reads its weights from {record.file}, which is not "
                                       f"in {graph.parent}: reinstall or use --runtime torch")
    _check_sha(pt, record.sha256, str(pt), record.name)


def _check_sha(path: Path, want: str, what: str, record: str) -> None:
    """``path``'s sha256 (cached by path, mtime and size) is ``want``, else a one-line :class:`WeightsError`."""
    digest = _cached_hash(path)
    if digest != want:
        raise WeightsError(f"{what} does not match the sha256 of record {record!r} (expected {want[:12]}..., got "
                           f"{digest[:12]}...): refusing to load it")


class Graph:
    """One ONNX graph run by ``cv2.dnn`` on a single image: ``graph(x)`` with ``x`` float32 [C,H,W] returns its one
    output [C',H',W'] (any input size: the graphs are exported with dynamic height and width)."""

    def __init__(self, path: Path) -> None:
        import cv2

        self.path = path
        try:
            self.net = cv2.dnn.readNetFromONNX(str(path))
        except cv2.error as e:
            msg = " ".join(str(e).split())[:200]
            raise WeightsError(f"lite graph {path} cannot be read by OpenCV's DNN module ({msg})") from None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.net.setInput(np.ascontiguousarray(x, dtype=np.float32)[None])
        return self.net.forward()[0]
