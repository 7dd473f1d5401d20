"""Learning curves from training logs: CPU minutes -> synthetic-validation EPE / bad-3 / AUSE, per run.

    python benchmarks/learning_curves.py RUN_DIR [RUN_DIR ...] [--out benchmarks/results/learning_curves]

Reads each RUN_DIR/log.jsonl (written by ``stereo-unc train``), writes a Markdown table and a PNG plot
(drawn with OpenCV, no matplotlib needed) of validation EPE against wall-clock minutes.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from stereo_unc.io.atomic import atomic_write_text

COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (23, 190, 207)]


#: a gap between two log records longer than this is a pause (a run resumed in a later session), not training
MAX_GAP_S = 180.0


def load(run: Path, offset: float = 0.0) -> dict:
    """Validation points of one run against *active* minutes: wall-clock time between consecutive log records,
    with pauses longer than MAX_GAP_S (resumes across sessions) counted as one median record interval."""
    recs = sorted((json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if x.strip()),
                  key=lambda r: (r["step"], r["kind"] != "train"))
    times = np.array([r["time"] for r in recs])
    gaps = np.diff(times, prepend=times[0]) if len(times) else times
    typical = float(np.median(gaps[gaps > 0])) if (gaps > 0).any() else 0.0
    gaps = np.where((gaps > MAX_GAP_S) | (gaps < 0), typical, gaps)
    active = offset + np.cumsum(gaps) / 60.0
    tr = [r for r in recs if r["kind"] == "train"]
    val = [{"minutes": float(active[i]), **r} for i, r in enumerate(recs) if r["kind"] == "val"]
    sps = float(np.median([r["samples_per_s"] for r in tr])) if tr else float("nan")
    return {"name": run.name, "val": val, "samples_per_s": sps, "steps": tr[-1]["step"] if tr else 0,
            "minutes": float(active[-1]) if len(active) else offset, "offset_minutes": offset}


def plot(curves: list[dict], path: Path, key: str = "epe", refs: dict[str, float] | None = None) -> None:
    w, h, m = 900, 520, 70
    img = np.full((h, w, 3), 255, np.uint8)
    xs = [v["minutes"] for c in curves for v in c["val"]] or [1]
    ys = [v[key] for c in curves for v in c["val"]] or [1]
    refs = refs or {}
    xmax, ymax = max(xs) * 1.05, max(ys + list(refs.values())) * 1.1
    cv2.rectangle(img, (m, 20), (w - 20, h - m), (0, 0, 0), 1)
    for i in range(6):
        yv = ymax * i / 5
        y = int(h - m - (h - m - 20) * i / 5)
        cv2.putText(img, f"{yv:.1f}", (8, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        xv = xmax * i / 5
        x = int(m + (w - 20 - m) * i / 5)
        cv2.putText(img, f"{xv:.0f}", (x - 8, h - m + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    for j, (label, yv) in enumerate(refs.items()):
        y = int(h - m - (h - m - 20) * yv / ymax)
        for x0 in range(m, w - 20, 12):
            cv2.line(img, (x0, y), (min(x0 + 6, w - 20), y), (90, 90, 90), 1, cv2.LINE_AA)
        cv2.putText(img, f"{label} {yv:.2f}", (m + 8 + 170 * j, y - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (90, 90, 90), 1, cv2.LINE_AA)
    cv2.putText(img, "minutes of CPU training (1-2 threads, shared 2-core machine)", (m + 120, h - 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"synthetic val {key.upper()}", (m + 5, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1,
                cv2.LINE_AA)
    for i, c in enumerate(curves):
        col = COLOURS[i % len(COLOURS)][::-1]
        pts = [(int(m + (w - 20 - m) * v["minutes"] / xmax), int(h - m - (h - m - 20) * v[key] / ymax))
               for v in c["val"]]
        for a, b in zip(pts, pts[1:], strict=False):
            cv2.line(img, a, b, col, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 3, col, -1)
        cv2.putText(img, c["name"], (w - 260, 60 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5, col, 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "learning_curves"))
    ap.add_argument("--chain", action="append", default=[], metavar="CHILD:PARENT",
                    help="CHILD was warm-started from PARENT's end: its minutes start where PARENT's end")
    ap.add_argument("--ref", action="append", default=[], metavar="LABEL=EPE", help="a horizontal reference line")
    a = ap.parse_args()
    parents = dict(c.split(":", 1) for c in a.chain)
    curves: list[dict] = []
    for r in a.runs:
        parent = parents.get(Path(r).name)
        done = {c["name"]: c for c in curves}
        curves.append(load(Path(r), done[parent]["minutes"] if parent in done else 0.0))
    refs = {k: float(v) for k, v in (x.split("=", 1) for x in a.ref)}
    lines = [f"References on the same validation set: {', '.join(f'{k} {v:.2f}' for k, v in refs.items())}", "",
             "| run | steps | samples/s | val (minutes: EPE / bad-3 % / AUSE-EPE total) |", "|---|---|---|---|"]
    for c in curves:
        pts = "; ".join(f"{v['minutes']:.0f}: {v['epe']:.2f} / {v['bad3']:.1f} / {v.get('ause_epe_total', 0):.2f}"
                        for v in c["val"])
        lines.append(f"| {c['name']} | {c['steps']} | {c['samples_per_s']:.2f} | {pts} |")
    atomic_write_text(Path(a.out + ".md"), "\n".join(lines) + "\n", overwrite=True)
    atomic_write_text(Path(a.out + ".json"), json.dumps(curves, indent=1) + "\n", overwrite=True)
    plot(curves, Path(a.out + ".png"), refs=refs)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
