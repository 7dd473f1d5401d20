"""Per-scene EPE against SGBM from saved benchmarks/realdev_eval.py runs: do new weights remove the worst cases?

    python benchmarks/realdev_compare.py --base RUN.json [RUN.json ...] --new RUN.json [--base-weights default]
        [--new-weights NAME] [--md OUT.md [--overwrite]]

``--base`` runs hold the reference weights (``--base-weights``) and SGBM; ``--new`` holds the weights tried
(``--new-weights``, default: the first that is not SGBM). Scenes are matched by (corruption, kind, name); for each
corruption and dataset the table gives both mean EPEs beside SGBM's, each one's worst scene (EPE / SGBM's on that
scene) and how many scenes are more than 10 % worse than SGBM (the issue's per-scene bar). Nothing is rerun.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

#: a scene counts against the weights when its EPE exceeds SGBM's by more than this factor
WORSE = 1.10


def _epes(rows: list[dict[str, Any]], weights: str) -> dict[tuple[str, str, str], float]:
    return {(r["corrupt"] or "clean", r["kind"], r["name"]): float(r["epe"]) for r in rows if r["weights"] == weights}


def compare(base_rows: list[dict[str, Any]], new_rows: list[dict[str, Any]], base_weights: str,
            new_weights: str) -> list[dict[str, Any]]:
    """One record per (corruption, dataset) present in all three: means, worst ratios and counts."""
    sg, b, n = _epes(base_rows, "sgbm"), _epes(base_rows, base_weights), _epes(new_rows, new_weights)
    groups: dict[tuple[str, str], list[tuple[str, float, float, float]]] = defaultdict(list)
    for k, v in n.items():
        if k in b and k in sg:
            groups[k[:2]].append((k[2], b[k], v, sg[k]))
    out = []
    for (corr, kind), xs in sorted(groups.items()):
        wb = max(xs, key=lambda x: x[1] / x[3])
        wn = max(xs, key=lambda x: x[2] / x[3])
        out.append({"corrupt": corr, "kind": kind, "scenes": len(xs),
                    "base_epe": sum(x[1] for x in xs) / len(xs), "new_epe": sum(x[2] for x in xs) / len(xs),
                    "sgbm_epe": sum(x[3] for x in xs) / len(xs),
                    "base_worst": (wb[0], wb[1] / wb[3]), "new_worst": (wn[0], wn[2] / wn[3]),
                    "base_over": sum(x[1] / x[3] > WORSE for x in xs),
                    "new_over": sum(x[2] / x[3] > WORSE for x in xs)})
    return out


def table(recs: list[dict[str, Any]], base_weights: str, new_weights: str) -> str:
    lines = [f"base = {base_weights}, new = {new_weights}; worst = the scene with the largest EPE / SGBM's EPE; "
             f"> {WORSE:g}x = scenes more than {100 * (WORSE - 1):.0f} % worse than SGBM", "",
             "| corrupt | data | n | base EPE | new EPE | SGBM EPE | base worst | new worst | > 1.1x base / new |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in recs:
        lines.append(f"| {r['corrupt']} | {r['kind']} | {r['scenes']} | {r['base_epe']:.3f} | {r['new_epe']:.3f} | "
                     f"{r['sgbm_epe']:.3f} | {r['base_worst'][1]:.2f} ({r['base_worst'][0]}) | "
                     f"{r['new_worst'][1]:.2f} ({r['new_worst'][0]}) | {r['base_over']} / {r['new_over']} |")
    nb, nn = sum(r["base_over"] for r in recs), sum(r["new_over"] for r in recs)
    lines += ["", f"scene x corruption rows more than {WORSE:g}x SGBM's EPE: base {nb}, new {nn} "
              f"(of {sum(r['scenes'] for r in recs)})"]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", nargs="+", required=True)
    ap.add_argument("--new", required=True)
    ap.add_argument("--base-weights", default="default")
    ap.add_argument("--new-weights", default=None)
    ap.add_argument("--md", default=None)
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --md file")
    a = ap.parse_args()
    if a.md and Path(a.md).exists() and not a.overwrite:
        raise SystemExit(f"realdev_compare: {a.md} exists (use --overwrite to replace it)")
    base_rows = [r for p in a.base for r in json.loads(Path(p).read_text())["rows"]]
    new_rows = json.loads(Path(a.new).read_text())["rows"]
    new_w = a.new_weights or next(r["weights"] for r in new_rows if r["weights"] != "sgbm")
    text = table(compare(base_rows, new_rows, a.base_weights, new_w), a.base_weights, new_w)
    print(text, end="")
    if a.md:
        from stereo_unc.io.atomic import atomic_write_text

        atomic_write_text(a.md, text, overwrite=a.overwrite)


if __name__ == "__main__":
    main()
