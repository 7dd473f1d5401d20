"""``python -m stereo_unc.lite.export [--weights NAME]``: the lite runtime's ONNX graphs from a record's .pt.

Exports the three conv stacks of a cue-head HybridStereo (the refinement U-Net's residual, the uncertainty U-Net's
1/2-resolution MoG-EL output, the cue head's 1/2-resolution output ``CueHead.half``, its 2x2 pooling included), and
the refinement ensemble's members (``NAME.member0.onnx``, ...; HybridConfig.members) with
``torch.onnx.export(dynamo=False, opset_version=17)`` and dynamic height / width, writes them next to the record's
.pt (``NAME.refine.onnx``, ...; their weights are read from the .pt itself, :func:`externalize`) and writes the
record's ``[lite]`` table (files, sha256, sizes, the .pt's sha256 and
the model's whole config) into its weights_spec/ file. Deterministic: the same .pt gives the same bytes. Needs
torch and onnx (the ``export`` extra); the runtime itself needs neither.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import sys
import warnings
from pathlib import Path
from typing import Any

from stereo_unc.errors import StereoUncError, WeightsError
from stereo_unc.lite.graphs import graph_names

OPSET = 17
#: the dummy input sizes traced (any size runs: height and width are dynamic)
_TRACE_HW = {"refine": (64, 96), "unc": (64, 96), "cue": (65, 93), "member": (64, 96)}


def export_graphs(model: Any) -> dict[str, bytes]:
    """The ONNX bytes of each conv stack of ``model`` (a cue-head HybridStereo in NCHW layout)."""
    import torch

    from stereo_unc.cue_hybrid import check_supported
    from stereo_unc.models.stacks import conv_stacks

    check_supported(model.cfg.to_dict())
    out: dict[str, bytes] = {}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, (net, cin) in conv_stacks(model.eval()).items():
            x = torch.zeros(1, cin, *_TRACE_HW[name.rstrip("0123456789")])
            buf = io.BytesIO()
            torch.onnx.export(net.eval(), (x,), buf, dynamo=False, opset_version=OPSET, input_names=["x"],
                              output_names=["y"], dynamic_axes={"x": {2: "h", 3: "w"}, "y": {2: "oh", 3: "ow"}})
            out[name] = buf.getvalue()
    return out


def externalize(data: bytes, source: Path) -> bytes:
    """The ONNX graph ``data`` with every initializer whose bytes are stored, uncompressed, in the zip archive
    ``source`` (a torch .pt: its tensors are stored entries) read from there instead (ONNX external data:
    ``location`` = the .pt's file name, beside the graph, at the entry's offset), so the wheel holds the weights
    once. Initializers the .pt does not hold stay in the graph."""
    import struct
    import zipfile

    import onnx
    from onnx import numpy_helper
    from onnx.external_data_helper import set_external_data

    index: dict[bytes, tuple[int, int]] = {}
    with zipfile.ZipFile(source) as z, open(source, "rb") as f:
        for info in z.infolist():
            if info.compress_type != zipfile.ZIP_STORED or info.file_size == 0:
                continue
            f.seek(info.header_offset)
            head = f.read(30)
            n_name, n_extra = struct.unpack("<HH", head[26:30])
            offset = info.header_offset + 30 + n_name + n_extra
            f.seek(offset)
            index.setdefault(hashlib.sha256(f.read(info.file_size)).digest(), (offset, info.file_size))
    model = onnx.load_from_string(data)
    for init in model.graph.initializer:
        arr = numpy_helper.to_array(init)
        raw = arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
        hit = index.get(hashlib.sha256(raw).digest())
        if hit is None:
            continue
        if not init.HasField("raw_data"):
            init.raw_data = raw
        set_external_data(init, location=source.name, offset=hit[0], length=hit[1])
        for name in ("raw_data", "float_data", "int32_data", "int64_data", "double_data"):
            init.ClearField(name)
        init.data_location = onnx.TensorProto.EXTERNAL
    return model.SerializeToString()


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise WeightsError(f"config value {v!r} cannot be written to the record")


def lite_table(source_sha256: str, files: dict[str, tuple[str, str, int]], config: dict[str, Any]) -> str:
    """The ``[lite]`` table (and ``[lite.config]``) as TOML text."""
    lines = ["[lite]",
             "# the torch-free runtime (stereo_unc.lite, predict --runtime lite): the conv stacks as ONNX graphs for",
             "# cv2.dnn, written by python -m stereo_unc.lite.export from the file whose sha256 is source_sha256",
             f'source_sha256 = "{source_sha256}"', f"opset = {OPSET}"]
    for name in graph_names(config):
        f, sha, size = files[name]
        lines.append(f'{name} = {{ file = "{f}", sha256 = "{sha}", size_bytes = {size} }}')
    lines += ["", "[lite.config]"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in config.items() if v is not None]
    return "\n".join(lines) + "\n"


def replace_lite_table(text: str, table: str) -> str:
    """``text`` (a record's TOML) with its ``[lite]`` / ``[lite.*]`` tables removed and ``table`` appended."""
    keep: list[str] = []
    inside = False
    pending: list[str] = []  # comments and blank lines inside [lite]: they belong to the table that follows
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("["):
            head = s.strip("[]").strip()
            inside = head == "lite" or head.startswith("lite.")
            if not inside:
                keep.extend(pending)
            pending = []
        if not inside:
            keep.append(line)
        elif not s or s.startswith("#"):
            pending.append(line)
        else:
            pending = []
    while keep and (not keep[-1].strip() or keep[-1].lstrip().startswith("# the torch-free runtime")):
        keep.pop()
    return "\n".join(keep) + "\n\n" + table


def _record_file(name: str) -> Path:
    import tomllib

    from stereo_unc.weights import SPEC_DIR

    for p in sorted(SPEC_DIR.glob("*.toml")):
        if tomllib.loads(p.read_text(encoding="utf-8")).get("name") == name:
            return p
    raise WeightsError(f"no weights record file for {name!r} in {SPEC_DIR}")


def write_graphs(model: Any, pt: Path, sha256: str) -> tuple[dict[str, tuple[str, str, int]], str]:
    """Export ``model``'s graphs beside its weights file ``pt`` (sha256 ``sha256``; the graphs read their weights
    from it, :func:`externalize`) as ``STEM.refine.onnx``, ...; returns ``{graph: (file, sha256, size)}`` and the
    record's ``[lite]`` table as TOML text."""
    import tomllib

    from stereo_unc.io.atomic import atomic_write_bytes

    graphs = {name: externalize(data, pt) for name, data in export_graphs(model).items()}
    files: dict[str, tuple[str, str, int]] = {}
    for name, data in graphs.items():
        f = f"{pt.stem}.{name}.onnx"
        atomic_write_bytes(pt.parent / f, data, overwrite=True)
        files[name] = (f, hashlib.sha256(data).hexdigest(), len(data))
    table = lite_table(sha256, files, model.cfg.to_dict())
    tomllib.loads(table)  # the table must parse
    return files, table


def export(weights: str = "default", write_record: bool = True) -> dict[str, Any]:
    """Export the graphs of record ``weights`` next to its file and (``write_record``) write its ``[lite]`` table;
    returns what was written."""
    import tomllib

    from stereo_unc.io.atomic import atomic_write_text
    from stereo_unc.weights import get_record, load_weights

    rec = get_record(weights)
    if rec.kind != "network":
        raise WeightsError(f"{rec.name}: classical weights have no network to export")
    loaded = load_weights(rec.name)  # verifies the .pt against the record
    assert rec.installed_path is not None
    folder = rec.installed_path.parent
    files, table = write_graphs(loaded.model, rec.installed_path, loaded.sha256)
    out: dict[str, Any] = {"record": rec.name, "folder": str(folder), "files": files, "table": table}
    if write_record:
        path = _record_file(rec.name)
        text = replace_lite_table(path.read_text(encoding="utf-8"), table)
        tomllib.loads(text)
        atomic_write_text(path, text, overwrite=True)
        out["record_file"] = str(path)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m stereo_unc.lite.export", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default="default", help="weights record name (default: the default)")
    ap.add_argument("--no-record", action="store_true", help="write the graphs only; print the [lite] table")
    a = ap.parse_args(argv)
    try:
        res = export(a.weights, write_record=not a.no_record)
    except StereoUncError as e:
        print(f"stereo-unc lite export: error: {e}", file=sys.stderr)
        raise SystemExit(e.exit_code) from None
    for name, (f, sha, size) in res["files"].items():
        print(f"{name:7s} {Path(res['folder']) / f}  {size} bytes  sha256 {sha}")
    if "record_file" in res:
        print(f"[lite] table written to {res['record_file']}")
    else:
        print(res["table"], end="")


if __name__ == "__main__":
    main()
