"""Default-model latency on a 741x497 pair (the Middlebury-Q size): warm (in one process) or cold (as users feel it).

    python benchmarks/predict_speed.py [--weights default] [--threads 2] [--repeats 5]            # warm
    python benchmarks/predict_speed.py --cold [--repeats 5] [--reference DIR]                   # cold
    python benchmarks/predict_speed.py --cold --runtime lite --reference-runtime torch --out R.json  # lite vs torch

Warm: the bundled scikit-image Motorcycle pair cropped to 741x497, one warm-up call, then ``--repeats`` calls of
``Predictor.predict`` in one process; median and p90 of each stage (range estimate, SGBM, network, moments) and of
the whole call. Writes benchmarks/results/predict_speed.json.

Cold: ``stereo-unc predict LEFT RIGHT -o TMP --overwrite --json REC`` in a fresh process per repeat (the console
script next to this interpreter, else ``python -m stereo_unc``), on Middlebury-Q Motorcycle when the shared data is
there (else the bundled pair written as PNGs, what ``python -m stereo_unc.demo`` runs). Wall clock of the whole
process, median of ``--repeats``, with the breakdown from the run's own record: ``startup`` (interpreter and CLI up
to the command), ``imports`` (torch and the inference stack), ``load`` (weights), ``read``, ``range``, ``sgbm``,
``network`` (the first forward), ``moments``, ``write`` and ``exit`` (the rest: argument handling, interpreter
teardown). ``--reference DIR`` also runs the code in DIR (a directory holding a ``stereo_unc`` package, e.g.
``git archive HEAD | tar -x -C DIR``) through ``PYTHONPATH``, interleaved with the current code (ref, current,
ref, ...) so that machine load affects both alike; ``--current DIR`` runs another tree as the current code. A
reference without the ``startup`` / ``imports`` / ``load`` records gets them as one figure with ``exit``. Child CPU
time (user / sys), minor page faults and peak RSS come from ``wait4``. Writes
benchmarks/results/predict_speed_cold.json. ``--runtime R`` passes ``predict --runtime R`` to the current code and
``--reference-runtime R`` runs the reference (the current tree unless ``--reference`` is given) with it, so
``--runtime lite --reference-runtime torch`` compares the torch-free runtime with the torch one, interleaved (the
stage breakdown comes from each run's sidecar, which both runtimes write alike). With ``--warm-too`` the warm numbers
of both are measured too (child processes per variant, interleaved; the torch predictor's).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"
MIDDLEBURY_Q = ROOT.parent / "shared" / "data" / "real" / "middlebury2014" / "trainingQ" / "Motorcycle"
STAGES = ("startup", "imports", "load", "read", "range", "sgbm", "network", "moments", "write", "exit")
TARGET_COLD_S = 3.0


def _bundled_pair(threads: int) -> tuple[Any, Any]:
    """The bundled Motorcycle pair cropped to 741x497, with torch set to ``threads``."""
    import torch

    from stereo_unc.data.samples import motorcycle

    torch.set_num_threads(threads)
    left, right = (x[:497] for x in motorcycle())
    return left, right


def _warm(weights: str, threads: int, repeats: int) -> dict[str, Any]:
    """In-process latency: one warm-up call, then ``repeats`` timed calls."""
    import numpy as np
    import torch

    from stereo_unc.inference.predictor import Predictor

    left, right = _bundled_pair(threads)
    t = time.perf_counter()
    p = Predictor(weights, threads=threads)
    load_s = time.perf_counter() - t
    p.predict(left, right)  # warm-up
    runs = [p.predict(left, right).meta["timings_s"] for _ in range(repeats)]
    stages = sorted({k for r in runs for k in r})
    table = {k: {"median": float(np.median([r.get(k, 0) for r in runs])),
                 "p90": float(np.percentile([r.get(k, 0) for r in runs], 90))} for k in stages}
    return {"weights": p.describe(), "size": [741, 497], "threads": threads, "repeats": repeats, "load_s": load_s,
            "stages_s": table, "machine": platform.processor() or platform.machine(), "torch": torch.__version__,
            "target_s": 3.0}


def _warm_pair(weights: str, baseline: str, threads: int, repeats: int) -> dict[str, Any]:
    """Two weights in one process, timed alternately (baseline, weights, baseline, ...) after one warm-up
    each, so that machine load falls on both alike; the ratio of the medians of the whole call."""
    import numpy as np

    from stereo_unc.inference.predictor import Predictor

    left, right = _bundled_pair(threads)
    preds = {"baseline": Predictor(baseline, threads=threads), "weights": Predictor(weights, threads=threads)}
    for p in preds.values():
        p.predict(left, right)
    runs: dict[str, list[dict[str, float]]] = {k: [] for k in preds}
    for _ in range(repeats):
        for k, p in preds.items():
            runs[k].append(p.predict(left, right).meta["timings_s"])
    out: dict[str, Any] = {"size": [741, 497], "threads": threads, "repeats": repeats,
                           "load_average": list(os.getloadavg())}
    for k, rs in runs.items():
        stages = sorted({s for r in rs for s in r})
        out[k] = {"weights": preds[k].describe()["weights"],
                  "stages_s": {s: float(np.median([r.get(s, 0) for r in rs])) for s in stages},
                  "total_runs_s": [r["total"] for r in rs]}
    out["ratio_total"] = out["weights"]["stages_s"]["total"] / out["baseline"]["stages_s"]["total"]
    return out


def _child_env(tree: str | None) -> dict[str, str]:
    env = dict(os.environ)
    if tree:
        env["PYTHONPATH"] = os.pathsep.join([str(Path(tree).resolve()), *filter(None, [env.get("PYTHONPATH")])])
    return env


def _cli() -> list[str]:
    script = Path(sys.executable).with_name("stereo-unc")  # the console script users run (not a pyenv shim)
    return [str(script)] if script.exists() else [sys.executable, "-m", "stereo_unc"]


def _pair(tmp: Path) -> tuple[Path, Path, str]:
    if (MIDDLEBURY_Q / "im0.png").exists():
        return MIDDLEBURY_Q / "im0.png", MIDDLEBURY_Q / "im1.png", "Middlebury-Q Motorcycle (741x497)"
    from stereo_unc.data.samples import motorcycle
    from stereo_unc.io.images import write_png

    left, right = motorcycle()
    lp, rp = tmp / "motorcycle_left.png", tmp / "motorcycle_right.png"
    write_png(lp, left[:497])
    write_png(rp, right[:497])
    return lp, rp, "bundled Motorcycle pair cropped to 741x497"


def _run_child(cmd: list[str], env: dict[str, str]) -> tuple[float, int, Any, str]:
    """Run ``cmd``; (wall seconds, exit code, the child's rusage, stderr tail)."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    return wall, proc.returncode, ru, err[-400:]


def _cold_once(tree: str | None, left: Path, right: Path, tmp: Path, threads: int | None,
               weights: str, runtime: str | None = None) -> dict[str, Any]:
    out, rec_path = tmp / "out", tmp / "rec.json"
    cmd = [*_cli(), "predict", str(left), str(right), "-o", str(out), "--overwrite", "--weights", weights,
           *(["--threads", str(threads)] if threads else []), *(["--runtime", runtime] if runtime else []),
           "--json", str(rec_path)]
    rec_path.unlink(missing_ok=True)
    wall, rc, ru, err = _run_child(cmd, _child_env(tree))
    if rc != 0:
        raise SystemExit(f"predict failed ({rc}) for {'reference ' + tree if tree else 'current'}: {err}")
    rec = json.loads(rec_path.read_text())
    ts = rec.get("timings_s", {})
    ps = {k: ts[k] for k in ("startup", "imports", "load") if k in ts}
    stages: dict[str, float] = {k: float(ts.get(k, 0.0)) for k in ("read", "range", "sgbm", "network", "moments")}
    stages["write"] = float(ts.get("write", 0.0))
    inside = float(ts.get("read", 0.0)) + float(ts.get("total", 0.0)) + stages["write"]
    if ps:
        stages.update({k: float(ps.get(k, 0.0)) for k in ("startup", "imports", "load")})
        stages["exit"] = wall - inside - sum(float(ps.get(k, 0.0)) for k in ("startup", "imports", "load"))
    else:  # a reference from before these records: start-up, imports and the weights load as one figure
        stages["startup+imports+load+exit"] = wall - inside
    return {"wall_s": wall, "user_s": ru.ru_utime, "sys_s": ru.ru_stime, "minflt": ru.ru_minflt,
            "peak_rss_mb": ru.ru_maxrss / 1024, "stages_s": stages, "weights": rec.get("weights", {}).get("name"),
            "runtime": rec.get("weights", {}).get("runtime")}


def _median_table(runs: list[dict[str, Any]]) -> dict[str, Any]:
    keys = sorted({k for r in runs for k in r["stages_s"]})
    med = {k: statistics.median(r["stages_s"].get(k, 0.0) for r in runs) for k in keys}
    out = {f"{k}_median": statistics.median(r[k] for r in runs) for k in ("wall_s", "user_s", "sys_s", "minflt",
                                                                            "peak_rss_mb")}
    out["wall_s_all"] = [round(r["wall_s"], 3) for r in runs]
    out["stages_s_median"] = med
    return out


def _warm_child(tree: str | None, weights: str, threads: int, repeats: int) -> dict[str, Any]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--weights", weights, "--threads", str(threads),
           "--repeats", str(repeats), "--_warm-child"]
    r = subprocess.run(cmd, env=_child_env(tree), capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"warm child failed: {r.stderr[-400:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _fmt_row(name: str, values: list[str]) -> str:
    return f"{name:28s}" + "".join(f"{v:>14s}" for v in values)


def cold(a: argparse.Namespace) -> None:
    # (name, tree, --runtime): the reference is another tree (--reference) and / or another runtime
    # (--reference-runtime, e.g. torch against --runtime lite) of the same code
    ref_tree = a.reference if a.reference else (a.current if a.reference_runtime else None)
    variants = ([("reference", ref_tree, a.reference_runtime)] if a.reference or a.reference_runtime else []) + \
        [("current", a.current, a.runtime)]
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name, _, _ in variants}
    warm: dict[str, list[dict[str, Any]]] = {name: [] for name, _, _ in variants}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        left, right, what = _pair(tmp)
        for i in range(a.repeats):
            for name, tree, rt in variants:  # interleaved: ref, current, ref, current, ...
                runs[name].append(_cold_once(tree, left, right, tmp, a.threads, a.weights, rt))
                print(f"  {name:9s} run {i + 1}: {runs[name][-1]['wall_s']:.2f} s", file=sys.stderr)
        if a.warm_too:
            for _ in range(max(1, a.warm_blocks)):
                for name, tree, _ in variants:  # the warm numbers are the torch predictor's
                    warm[name].append(_warm_child(tree, a.weights, a.threads or 2, a.repeats))
    shown = [Path(_cli()[0]).name, "predict", "L", "R", "-o", "TMP", "--overwrite",
             *(["--threads", str(a.threads)] if a.threads else [])]
    res: dict[str, Any] = {"pair": what, "command": " ".join(shown),
                           "threads": a.threads, "repeats": a.repeats, "weights": a.weights,
                           "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                           "load_average": os.getloadavg(), "target_cold_s": TARGET_COLD_S,
                           "note": "variants interleaved run by run; medians over repeats"}
    for name, tree, rt in variants:
        res[name] = {"tree": str(Path(tree).resolve()) if tree else str(ROOT), "runtime_option": rt,
                     "runtime": runs[name][-1].get("runtime"), **_median_table(runs[name]), "runs": runs[name]}
        if warm[name]:
            res[name]["warm"] = {"network_s_median": statistics.median(w["stages_s"]["network"]["median"]
                                                                        for w in warm[name]),
                                 "total_s_median": statistics.median(w["stages_s"]["total"]["median"]
                                                                      for w in warm[name]),
                                 "blocks": warm[name]}
    if "reference" in res and "current" in res:
        res["ratio_wall_current_over_reference"] = res["current"]["wall_s_median"] / res["reference"]["wall_s_median"]
    from stereo_unc.io.atomic import atomic_write_text

    atomic_write_text(Path(a.out), json.dumps(res, indent=2) + "\n", overwrite=True)
    names = [n for n, _, _ in variants]
    print(f"cold stereo-unc predict, {what}, median of {a.repeats} fresh processes (load avg "
          f"{res['load_average'][0]:.1f})")
    print(_fmt_row("", names))
    print(_fmt_row("runtime", [str(res[n]["runtime"]) for n in names]))
    for k in ("wall_s", "user_s", "sys_s", "minflt", "peak_rss_mb"):
        print(_fmt_row(k, [f"{res[n][k + '_median']:.3f}" if k != "minflt" else f"{res[n][k + '_median']:.0f}"
                           for n in names]))
    stages = [s for s in (*STAGES, "startup+imports+load+exit") if any(s in res[n]["stages_s_median"] for n in names)]
    for s in stages:
        print(_fmt_row("  " + s, [f"{res[n]['stages_s_median'][s]:.3f}" if s in res[n]["stages_s_median"] else "-"
                                  for n in names]))
    for n in names:
        if "warm" in res[n]:
            print(_fmt_row(f"warm total ({n})", [f"{res[n]['warm']['total_s_median']:.3f}"]))
    if "ratio_wall_current_over_reference" in res:
        print(f"ratio current / reference (wall, median): {res['ratio_wall_current_over_reference']:.2f}")
    print(f"target: cold wall <= {TARGET_COLD_S} s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default="default")
    ap.add_argument("--threads", type=int, default=None, help="torch / OpenCV threads (warm default 2; cold: not "
                    "passed, the CLI's default)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cold", action="store_true", help="fresh process per repeat (see the module docstring)")
    ap.add_argument("--reference", default=None, help="with --cold: a tree holding the reference stereo_unc")
    ap.add_argument("--current", default=None, help="with --cold: run this tree instead of the installed code")
    ap.add_argument("--runtime", default=None, help="with --cold: predict --runtime for the current code (auto, torch, "
                    "lite; default: not passed)")
    ap.add_argument("--reference-runtime", default=None, help="with --cold: also run the reference with this --runtime "
                    "(the current tree unless --reference is given), e.g. --runtime lite --reference-runtime torch")
    ap.add_argument("--warm-too", action="store_true", help="with --cold: also the warm numbers of each variant")
    ap.add_argument("--warm-blocks", type=int, default=2, help="with --warm-too: child processes per variant")
    ap.add_argument("--baseline", default=None, help="warm: also these weights, interleaved in one process, and "
                    "the ratio of the medians (e.g. the previous default: weights/mogel-hybrid-sgbm-robust-unc-k20.pt)")
    ap.add_argument("--out", default=None)
    ap.add_argument("--_warm-child", dest="warm_child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.cold:
        a.out = a.out or str(RESULTS / "predict_speed_cold.json")
        cold(a)
        return
    if a.baseline:
        from stereo_unc.io.atomic import atomic_write_text

        res = _warm_pair(a.weights, a.baseline, a.threads or 2, a.repeats)
        atomic_write_text(Path(a.out or RESULTS / "predict_speed_pair.json"), json.dumps(res, indent=2) + "\n",
                          overwrite=True)
        for k in ("baseline", "weights"):
            st = res[k]["stages_s"]
            print(f"{k:8s} {res[k]['weights']}: " + ", ".join(f"{s} {v:.3f}" for s, v in st.items()))
        print(f"total median ratio weights / baseline = {res['ratio_total']:.2f} (load {res['load_average'][0]:.1f})")
        return
    res = _warm(a.weights, a.threads or 2, a.repeats)
    if a.warm_child:
        print(json.dumps(res))
        return
    from stereo_unc.io.atomic import atomic_write_text

    atomic_write_text(Path(a.out or RESULTS / "predict_speed.json"), json.dumps(res, indent=2) + "\n", overwrite=True)
    table = res["stages_s"]
    for k in table:
        print(f"{k:10s} median {table[k]['median']:.3f} s  p90 {table[k]['p90']:.3f} s")
    print(f"load {res['load_s']:.2f} s; total median {table['total']['median']:.2f} s (target <= 3 s)")


if __name__ == "__main__":
    main()
