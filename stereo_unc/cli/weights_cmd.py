"""``stereo-unc weights list|show|verify``: the weights records of weights_spec/."""

from __future__ import annotations

import typer
from rich.table import Table

from stereo_unc.cli.common import JSON_HELP, console, emit_json

weights_app = typer.Typer(help="List, show and verify the weights records (weights_spec/).", no_args_is_help=True,
                          rich_markup_mode=None)


def _as_dict(rec) -> dict:  # noqa: ANN001 - a WeightsRecord
    d = {k: getattr(rec, k) for k in rec.__dataclass_fields__ if k != "data"}
    d.update(rec.data)
    if rec.file:
        p = rec.installed_path
        d["installed"] = p is not None
        d["installed_path"] = str(p) if p is not None else None
    return d


@weights_app.command("list")
def list_cmd(json_path: str = typer.Option(None, "--json", help=JSON_HELP)) -> None:
    """One line per weights record, plus the registered architectures."""
    from stereo_unc.models.registry import get_entry, list_models
    from stereo_unc.weights import default_name, records

    recs = records()
    archs = [{"name": n, "family": get_entry(n).family, "description": get_entry(n).description}
             for n in list_models()]
    if json_path:
        emit_json({"weights": [_as_dict(r) for r in recs.values()], "default": default_name(),
                   "architectures": archs}, json_path)
        if json_path == "-":
            return
    t = Table(title="weights")
    # names are what users type: never elide them (the other columns give way on a narrow terminal)
    t.add_column("name", no_wrap=True, overflow="fold", min_width=max((len(n) for n in recs), default=4))
    for c in ("architecture", "params", "MB", "default"):
        t.add_column(c, overflow="ellipsis")
    t.add_column("installed", no_wrap=True, min_width=8)  # package / weights/ / no
    where = {"package": "package", "repo weights/": "weights/", "not installed": "no", "-": "-"}
    for r in recs.values():  # classical records have no architecture: say what they are instead
        t.add_row(r.name, r.architecture or r.kind, str(r.data.get("params", "-")),
                  f"{r.size_bytes / 1e6:.2f}" if r.size_bytes else "-", "yes" if r.default else "",
                  where[r.location])
    console.print(t)
    notes = ["installed: package = shipped in the wheel (stereo_unc/weights/)"]
    if any(r.location == "repo weights/" for r in recs.values()):
        notes.append("weights/ = the repository's weights/ folder (a checkout only)")
    if any(r.location == "not installed" for r in recs.values()):
        notes.append("no = record kept, file not installed: load it with --weights PATH/FILE.pt (weights/ in the "
                     "repository)")
    console.print("; ".join(notes), markup=False, highlight=False)
    a = Table(title="architectures (untrained; --weights takes a name above or a checkpoint)")
    a.add_column("name", no_wrap=True)
    a.add_column("family")
    a.add_column("description")
    for x in archs:
        a.add_row(x["name"], x["family"], x["description"])
    console.print(a)


@weights_app.command("show")
def show_cmd(name: str = typer.Argument(..., help="Weights record name (or 'default')."),
             json_path: str = typer.Option(None, "--json", help=JSON_HELP)) -> None:
    """Everything a record says: architecture, config, file, sha256, metrics and how they were measured."""
    import tomllib

    from stereo_unc.weights import SPEC_DIR, get_record

    rec = get_record(name)
    d = _as_dict(rec)
    if json_path:
        emit_json(d, json_path)
        if json_path == "-":
            return
    src = next((p for p in SPEC_DIR.glob("*.toml") if tomllib.loads(p.read_text()).get("name") == rec.name), None)
    console.print(src.read_text() if src else d, markup=False, highlight=False)


@weights_app.command("verify")
def verify_cmd(json_path: str = typer.Option(None, "--json", help=JSON_HELP)) -> None:
    """Check every installed network record's file against its sha256 (a mismatch is an error), and the lite
    runtime's ONNX graphs of records that list them ([lite]); records whose file is not installed are skipped with a
    note."""
    from stereo_unc.errors import WeightsError
    from stereo_unc.lite.graphs import lite_spec, verify_graphs
    from stereo_unc.weights import records, verify

    results, bad = [], []
    for r in records().values():
        if r.kind != "network":
            continue
        p = r.installed_path
        if p is None:
            results.append({"name": r.name, "ok": None, "skipped": "not installed", "file": r.file})
            continue
        try:
            row = {"name": r.name, "ok": True, "sha256": verify(r), "path": str(p)}
            spec = lite_spec(r)
            if spec is not None:
                row["lite"] = {k: str(v) for k, v in verify_graphs(r, spec).items()}
            results.append(row)
        except WeightsError as e:
            results.append({"name": r.name, "ok": False, "error": str(e), "path": str(p)})
            bad.append(str(e))
    emit_json(results, json_path)
    if json_path != "-":
        for x in results:
            if x["ok"] is None:
                console.print(f"--  {x['name']} (not installed: skipped)", markup=False)
            else:
                lite = " (+ lite graphs)" if x.get("lite") else ""
                console.print(f"{'ok ' if x['ok'] else 'BAD'} {x['name']}{lite}", markup=False)
    if bad:
        raise WeightsError(bad[0])


@weights_app.command("export")
def export_cmd(checkpoint: str = typer.Argument(..., help="Training checkpoint (RUN_DIR/last.pt)."),
               out: str = typer.Argument(..., help="Output weights file (e.g. stereo_unc/weights/NAME.pt)."),
               set_: list[str] = typer.Option([], "--set", help="Change a model config value at export "
                                              "(key=value, e.g. hole_residual=2.0)."),
               overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing file."),
               json_path: str = typer.Option(None, "--json", help=JSON_HELP)) -> None:
    """Strip a training checkpoint to inference weights; prints sha256, size and parameters for the record."""
    from pathlib import Path

    from stereo_unc.errors import OutputExistsError
    from stereo_unc.training.config import parse_assignments
    from stereo_unc.weights import export_weights, load_weights

    if Path(out).exists() and not overwrite:
        raise OutputExistsError(f"{out} exists (use --overwrite to replace it)")
    changes = parse_assignments(set_, "key=value")
    digest = export_weights(checkpoint, out, config_changes=changes)
    model = load_weights(out).model
    res = {"file": out, "sha256": digest, "size_bytes": Path(out).stat().st_size,
           "params": sum(p.numel() for p in model.parameters()), "config_changes": changes}
    emit_json(res, json_path or "-")


def register(app: typer.Typer) -> None:
    app.add_typer(weights_app, name="weights")
