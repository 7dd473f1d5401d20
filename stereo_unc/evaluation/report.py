"""Human and tabular views of ``evaluate`` / ``evaluate_fgsm`` results: rich tables and CSV.

Tables: :func:`disparity_table` (per image and aggregate, one row per evaluated region),
:func:`uncertainty_table` (aggregate ranking metrics per uncertainty kind plus the predictive block),
:func:`compare_table` (runs side by side), :func:`attack_table` (one row per FGSM epsilon).
CSV (:func:`csv_rows`, :func:`write_csv`): one row per (run, epsilon, image) plus an ``ALL`` row per run with
the aggregate; columns are the flattened metric names (``disparity.all.D1-all``,
``uncertainty.total.ause_epe``).
"""

from __future__ import annotations

import csv
import io
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from rich.table import Table

__all__ = [
    "disparity_columns",
    "region_names",
    "disparity_table",
    "uncertainty_table",
    "predictive_table",
    "compare_table",
    "attack_table",
    "flatten",
    "csv_rows",
    "csv_text",
    "write_csv",
]

Column = tuple[str, tuple[str, ...]]  # header, keys tried in order

_KITTI: list[Column] = [
    ("D1-bg", ("D1-bg",)),
    ("D1-fg", ("D1-fg",)),
    ("D1-all", ("D1-all",)),
    ("EPE", ("EPE",)),
    ("bad-1", ("bad-1",)),
    ("bad-2", ("bad-2",)),
    ("bad-3", ("bad-3",)),
    ("density %", ("density",)),
]
_MIDDLEBURY: list[Column] = [(f"bad-{t}", (f"bad-{t}",)) for t in ("0.5", "1", "2", "3", "4")] + [
    ("avgerr", ("avgerr",)),
    ("rms", ("rms",)),
    ("A50", ("A50",)),
    ("A90", ("A90",)),
    ("A95", ("A95",)),
    ("A99", ("A99",)),
    ("density %", ("density",)),
]
_ETH3D: list[Column] = [
    ("bad-1", ("bad-1",)),
    ("bad-2", ("bad-2",)),
    ("bad-4", ("bad-4",)),
    ("avgerr", ("avgerr",)),
    ("rms", ("rms",)),
    ("density %", ("density",)),
]
_SCENEFLOW: list[Column] = [
    ("EPE", ("EPE", "EPE-pooled")),
    ("EPE-mean-img", ("EPE-mean-img",)),
    ("bad-1", ("bad-1",)),
    ("bad-3", ("bad-3",)),
    ("density %", ("density",)),
]
_UNC: list[Column] = [
    ("AUSE-EPE", ("ause_epe",)),
    ("AURG-EPE", ("aurg_epe",)),
    ("AUSE-bad3", ("ause_bad3",)),
    ("AURG-bad3", ("aurg_bad3",)),
    ("AUC-conf", ("auc_conf",)),
    ("AUC-opt", ("auc_opt",)),
    ("Spearman", ("spearman",)),
    ("err²/var", ("err2_over_var",)),
]
_PRED: list[Column] = [
    ("NLL", ("nll",)),
    ("cov@50", ("coverage@0.5",)),
    ("cov@68", ("coverage@0.68",)),
    ("cov@90", ("coverage@0.9",)),
    ("cov@95", ("coverage@0.95",)),
    ("AUCE", ("auce",)),
    ("width@68", ("sharpness@0.68",)),
    ("width@95", ("sharpness@0.95",)),
    ("AUCE-19", ("auce_curve",)),
]
# the headline metrics of each dataset for the compact (compare / attack) tables: (region, column)
_HEADLINE: dict[str, list[tuple[str, Column]]] = {
    "kitti": [
        ("all", ("D1-all", ("D1-all",))),
        ("all", ("EPE", ("EPE",))),
        ("all", ("bad-3", ("bad-3",))),
        ("all", ("density %", ("density",))),
    ],
    "middlebury2014": [
        ("nonocc", ("bad-2 nonocc", ("bad-2",))),
        ("all", ("bad-2 all", ("bad-2",))),
        ("nonocc", ("avgerr nonocc", ("avgerr",))),
        ("all", ("avgerr all", ("avgerr",))),
    ],
    "eth3d": [
        ("nonocc", ("bad-1 nonocc", ("bad-1",))),
        ("all", ("bad-1 all", ("bad-1",))),
        ("all", ("avgerr all", ("avgerr",))),
    ],
    "sceneflow": [
        ("lt192", ("EPE <192", ("EPE", "EPE-pooled"))),
        ("lt192", ("bad-3 <192", ("bad-3",))),
        ("all", ("EPE all", ("EPE", "EPE-pooled"))),
    ],
}


def _family(key: str) -> str:
    if key.startswith("middlebury"):  # the 2001-2006 sets are scored with MiddEval3's definitions
        return "middlebury2014"
    return "kitti" if key in ("kitti2015", "kitti2012", "generic") else key


def disparity_columns(key: str) -> list[Column]:
    """The disparity-metric columns shown for dataset ``key``."""
    return {"kitti": _KITTI, "middlebury2014": _MIDDLEBURY, "eth3d": _ETH3D, "sceneflow": _SCENEFLOW}[
        _family(key)
    ]


def region_names(key: str, metrics: Mapping[str, Any]) -> list[str]:
    """Regions present in one metrics dict, in display order."""
    order = {"kitti": ("all", "noc"), "middlebury2014": ("nonocc", "all"), "eth3d": ("nonocc", "all")}
    if _family(key) == "sceneflow":
        lt = [k for k in metrics if k.startswith("lt")]
        return [*lt, "all"] if "all" in metrics else lt
    return [r for r in order[_family(key)] if isinstance(metrics.get(r), Mapping)]


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, (int, float)):
        if isinstance(v, float) and math.isnan(v):
            return "nan"
        if v and abs(v) < 0.5 * 10.0**-digits:  # would print as 0.000: keep its size visible
            return f"{v:.2e}"
        return f"{v:.{digits}f}"
    return str(v)


def _lookup(region: Mapping[str, Any], parent: Mapping[str, Any], keys: Sequence[str]) -> Any:
    for k in keys:
        if k in region:
            return region[k]
    for k in keys:  # Middlebury / ETH3D keep density beside the regions
        if k in parent and not isinstance(parent[k], Mapping):
            return parent[k]
    return None


def disparity_table(result: Mapping[str, Any], per_image: bool = True) -> Table:
    """Per-image and aggregate disparity metrics of one ``evaluate`` result, one row per region."""
    key = result["dataset"]
    cols = disparity_columns(key)
    t = Table(title=f"{key}: {result.get('label', '')} (disparity, %: rates; px: EPE/avgerr/rms/A*)")
    t.add_column("image")
    t.add_column("region")
    for h, _ in cols:
        t.add_column(h, justify="right")
    rows: list[tuple[str, Mapping[str, Any] | None]] = []
    if per_image:
        rows += [(r["name"], r.get("disparity")) for r in result.get("per_image", [])]
    agg = result.get("aggregate", {}).get("disparity") or {}
    rows.append((f"ALL ({agg.get('images', 0)})", agg if agg.get("images") else None))
    for i, (name, m) in enumerate(rows):
        if m is None:
            t.add_row(name, "-", *["-"] * len(cols))
            continue
        for j, reg in enumerate(region_names(key, m)):
            vals = [_fmt(_lookup(m[reg], m, keys)) for _, keys in cols]
            t.add_row(
                name if j == 0 else "",
                reg,
                *vals,
                end_section=(i == len(rows) - 2 and per_image and j == len(region_names(key, m)) - 1),
            )
    return t


def uncertainty_table(result: Mapping[str, Any]) -> Table | None:
    """Aggregate uncertainty metrics (rows aleatoric / epistemic / total, then the predictive block)."""
    unc = (result.get("aggregate") or {}).get("uncertainty")
    if not unc or not unc.get("images"):
        return None
    t = Table(
        title=f"uncertainty: {result.get('label', '')} ({unc['images']} images, {unc.get('pixels', 0)} px, "
        f"{unc.get('steps')} sparsification steps, not normalised)"
    )
    t.add_column("uncertainty")
    for h, _ in _UNC:
        t.add_column(h, justify="right")
    for kind in ("aleatoric", "epistemic", "total"):
        d = unc.get(kind, {})
        t.add_row(kind, *[_fmt(_lookup(d, {}, keys)) for _, keys in _UNC])
    return t


def predictive_table(result: Mapping[str, Any]) -> Table | None:
    """Aggregate predictive-distribution metrics: mixture NLL, interval coverage / width, AUCE (pooled)."""
    unc = (result.get("aggregate") or {}).get("uncertainty")
    pred = (unc or {}).get("predictive")
    if not pred:
        return None
    t = Table(
        title=f"predictive distribution: {result.get('label', '')} (pooled over pixels; coverage of "
        "central intervals vs nominal; width in px)"
    )
    for h, _ in _PRED:
        t.add_column(h, justify="right")
    t.add_row(*[_fmt(_lookup(pred, {}, keys)) for _, keys in _PRED])
    return t


def _headline(key: str) -> list[tuple[str, Column]]:
    return _HEADLINE[_family(key)]


def _agg_value(agg: Mapping[str, Any] | None, region: str, keys: Sequence[str]) -> Any:
    if not agg or region not in agg:
        return None
    return _lookup(agg[region], agg, keys)


def compare_table(results: Sequence[Mapping[str, Any]]) -> Table:
    """Aggregate metrics of several runs on the same dataset, side by side (one column per run)."""
    key = results[0]["dataset"]
    t = Table(title=f"{key}: comparison (aggregate over images)")
    t.add_column("metric")
    for r in results:
        t.add_column(str(r.get("label", "?")), justify="right")
    aggs = [r.get("aggregate", {}).get("disparity") for r in results]
    regions = region_names(key, next((a for a in aggs if a and a.get("images")), {}) or {})
    for reg in regions:
        for h, keys in disparity_columns(key):
            vals = [_agg_value(a, reg, keys) for a in aggs]
            if all(v is None for v in vals):
                continue
            t.add_row(f"{reg} {h}", *[_fmt(v) for v in vals])
    rows = [
        ("total AUSE-EPE", ("total", "ause_epe")),
        ("total AURG-EPE", ("total", "aurg_epe")),
        ("total Spearman", ("total", "spearman")),
        ("epistemic AUSE-EPE", ("epistemic", "ause_epe")),
        ("NLL", ("predictive", "nll")),
        ("cov@68", ("predictive", "coverage@0.68")),
        ("cov@95", ("predictive", "coverage@0.95")),
        ("AUCE", ("predictive", "auce")),
    ]
    t.add_section()
    for label, (sec, k) in rows:
        vals = []
        for r in results:
            u = r.get("aggregate", {}).get("uncertainty") or {}
            vals.append((u.get(sec) or {}).get(k))
        t.add_row(label, *[_fmt(v) for v in vals])
    t.add_row("mean epistemic (px^2)", *[_fmt(r.get("aggregate", {}).get("mean_epistemic")) for r in results])
    return t


def attack_table(result: Mapping[str, Any]) -> Table:
    """One row per FGSM epsilon: headline disparity metrics, the attacked loss, mean uncertainties, NLL."""
    key = result["dataset"]
    head = _headline(key)
    t = Table(title=f"FGSM on {key}: {result.get('label', '')} (epsilon in [0, 1] image units; 0 = clean)")
    t.add_column("epsilon", justify="right")
    for _, (h, _k) in head:
        t.add_column(h, justify="right")
    for h in ("smooth-L1", "mean epistemic", "mean aleatoric", "NLL", "cov@90", "AUSE-EPE total"):
        t.add_column(h, justify="right")
    for row in result["per_epsilon"]:
        agg = row["aggregate"]
        d = agg.get("disparity")
        u = agg.get("uncertainty") or {}
        pred = u.get("predictive") or {}
        t.add_row(
            f"{row['epsilon']:g}",
            *[_fmt(_agg_value(d, reg, keys)) for reg, (_h, keys) in head],
            _fmt(agg.get("smooth_l1")),
            _fmt(agg.get("mean_epistemic"), 4),
            _fmt(agg.get("mean_aleatoric"), 4),
            _fmt(pred.get("nll")),
            _fmt(pred.get("coverage@0.9")),
            _fmt((u.get("total") or {}).get("ause_epe")),
        )
    return t


# ------------------------------------------------------------------------------------------ CSV


_SKIP = {"notes", "curves", "calibration", "grad_nonzero", "name", "epsilon"}


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict -> ``{"a.b.c": scalar}``; lists, notes and curves are left out."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if k in _SKIP:
            continue
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, name + "."))
        elif isinstance(v, (int, float, str, bool)) or v is None:
            out[name] = v
    return out


def _result_rows(res: Mapping[str, Any], epsilon: float | None) -> Iterable[dict[str, Any]]:
    label = res.get("label", "")
    if "per_epsilon" in res:
        for row in res["per_epsilon"]:
            yield from _result_rows(
                {"label": label, "per_image": row["per_image"], "aggregate": row["aggregate"]}, row["epsilon"]
            )
        return
    for r in res.get("per_image", []):
        base = {"run": label, "epsilon": epsilon, "image": r["name"]}
        body = {k: v for k, v in r.items() if k != "name"}
        yield {**base, **flatten(body)}
    yield {"run": label, "epsilon": epsilon, "image": "ALL", **flatten(res.get("aggregate", {}))}


def csv_rows(
    results: Mapping[str, Any] | Sequence[Mapping[str, Any]],
) -> tuple[list[str], list[dict[str, Any]]]:
    """Header and rows for one result or a list of results (``evaluate`` or ``evaluate_fgsm``)."""
    items = [results] if isinstance(results, Mapping) else list(results)
    rows = [row for res in items for row in _result_rows(res, None)]
    header: list[str] = []
    seen: set[str] = set()
    for row in rows:
        for k in row:
            if k not in seen:
                seen.add(k)
                header.append(k)
    if all(r.get("epsilon") is None for r in rows):
        header.remove("epsilon")
    return header, rows


def csv_text(results: Mapping[str, Any] | Sequence[Mapping[str, Any]]) -> str:
    """The CSV document (see the module docstring)."""
    header, rows = csv_rows(results)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=header, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in header})
    return buf.getvalue()


def write_csv(
    results: Mapping[str, Any] | Sequence[Mapping[str, Any]], path: str | Path, overwrite: bool = False
) -> None:
    """Write :func:`csv_text` to ``path`` atomically ('-' for stdout)."""
    text = csv_text(results)
    if str(path) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    from stereo_unc.io.atomic import atomic_write_text

    atomic_write_text(path, text, overwrite=overwrite)
