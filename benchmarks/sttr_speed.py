"""STTR inference speed and peak memory: ours vs. the official implementation (when available).

    python benchmarks/sttr_speed.py [--height 384 --width 1248 --downsample 3 --threads 2]
                                    [--official /tmp/official-sttr] [--checkpoint CKPT] [--out JSON]

Each implementation runs in its own fresh process (peak RSS = that process's ru_maxrss), on the same input pair:
the shared fixture pair resized to the requested size (random images if the fixture is absent), with the
fixture checkpoint (or random official-format weights). The official code is used only when ``--official``
points at a tree laid out by ../shared/tools/official_sttr/layout.sh (needs a fetched snapshot); it then also
reports the output differences between the two. Not a unit test: timings depend on the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stereo_unc.io.atomic import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
FIX = SHARED / "fixtures" / "sttr_parity"
RUNNER = SHARED / "tools" / "official_sttr" / "run.py"


def _prepare(tmp: Path, h: int, w: int, checkpoint: str | None) -> tuple[Path, Path, Path]:
    import cv2
    import torch

    left, right = tmp / "left.png", tmp / "right.png"
    if (FIX / "left.png").is_file():
        for src, dst in ((FIX / "left.png", left), (FIX / "right.png", right)):
            img = cv2.imread(str(src))
            cv2.imwrite(str(dst), cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR))
    else:
        rng = np.random.default_rng(0)
        img = rng.integers(0, 255, (h, w + 8, 3), dtype=np.uint8)
        cv2.imwrite(str(left), img[:, 8:])
        cv2.imwrite(str(right), img[:, :-8])
    if checkpoint:
        return left, right, Path(checkpoint)
    if (FIX / "checkpoint.pth.tar").is_file():
        return left, right, FIX / "checkpoint.pth.tar"
    sys.path.insert(0, str(ROOT))
    from stereo_unc.models.sttr import STTR_CONFIGS, build_sttr

    torch.manual_seed(0)
    ck = tmp / "random.pth.tar"
    torch.save({"state_dict": build_sttr(STTR_CONFIGS["sttr"]).state_dict()}, ck)
    return left, right, ck


def _child_ours(args: argparse.Namespace) -> None:
    import cv2
    import torch

    torch.set_num_threads(args.threads)
    sys.path.insert(0, str(ROOT))
    from stereo_unc.models.sttr import load_sttr_checkpoint, normalize

    model, _ = load_sttr_checkpoint(args.checkpoint)

    def read(p: str) -> torch.Tensor:
        return normalize(torch.from_numpy(cv2.imread(p)[..., ::-1].copy()).permute(2, 0, 1)[None])

    left, right = read(args.left), read(args.right)
    t = time.perf_counter()
    with torch.no_grad():
        out = model(left, right, downsample=args.downsample)
    dt = time.perf_counter() - t
    np.savez(args.save, disp_pred=out["disp"][0].numpy(), occ_pred=out["occ"][0].numpy(),
             disp_pred_low_res=out["disp_low_res"][0].numpy())
    print(json.dumps({"seconds": dt, "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}))


def _run(cmd: list[str], env: dict[str, str]) -> str:
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"failed: {' '.join(cmd)}\n{res.stderr[-2000:]}")
    return res.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--width", type=int, default=1248)
    ap.add_argument("--downsample", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--official", default=os.environ.get("OSTTR"), help="laid-out official tree (optional)")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "sttr_speed.json"))
    ap.add_argument("--child-ours", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--left"), ap.add_argument("--right"), ap.add_argument("--save")
    args = ap.parse_args()
    if args.child_ours:
        _child_ours(args)
        return

    result: dict[str, object] = {"height": args.height, "width": args.width, "downsample": args.downsample,
                                 "threads": args.threads, "load_avg_start": os.getloadavg()}
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), THREADS=str(args.threads))
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        left, right, ck = _prepare(tmp, args.height, args.width, args.checkpoint)
        result["checkpoint"] = str(ck)
        ours_npz = tmp / "ours.npz"
        out = _run([sys.executable, __file__, "--child-ours", "--left", str(left), "--right", str(right),
                    "--checkpoint", str(ck), "--save", str(ours_npz), "--downsample", str(args.downsample),
                    "--threads", str(args.threads)], env)
        result["ours"] = json.loads(out.strip().splitlines()[-1])
        print(f"ours     {args.height}x{args.width} stride {args.downsample}, {args.threads} threads: "
              f"{result['ours']['seconds']:.1f} s, peak RSS {result['ours']['peak_rss_gb']:.2f} GB", flush=True)
        if args.official and (Path(args.official) / "module" / "sttr.py").is_file() and RUNNER.is_file():
            off_npz = tmp / "official.npz"
            out = _run([sys.executable, str(RUNNER), str(ck), str(left), str(right), str(args.downsample),
                        str(off_npz)], dict(env, OSTTR=args.official))
            line = [ln for ln in out.splitlines() if ln.startswith("official")][-1]
            secs = float(line.split(":")[1].split("s,")[0])
            rss = float(line.split("peak RSS")[1].split("GB")[0])
            result["official"] = {"seconds": secs, "peak_rss_gb": rss}
            a, b = np.load(ours_npz), np.load(off_npz)
            result["diff"] = {k: {"max_abs": float(np.abs(a[k] - b[k]).max()),
                                  "frac_within_0.01": float((np.abs(a[k] - b[k]) < 0.01).mean())} for k in b}
            result["speedup"] = secs / result["ours"]["seconds"]
            result["memory_ratio"] = result["ours"]["peak_rss_gb"] / rss
            print(f"official {args.height}x{args.width} stride {args.downsample}, {args.threads} threads: "
                  f"{secs:.1f} s, peak RSS {rss:.2f} GB")
            print(f"speed-up {result['speedup']:.2f}x, memory {result['memory_ratio']:.2f} of official; "
                  f"output diff {json.dumps(result['diff'])}")
        else:
            print("official code not available (fetch mli0603/stereo-transformer, lay it out with "
                  "../shared/tools/official_sttr/layout.sh, pass --official DIR): ours only")
    result["load_avg_end"] = os.getloadavg()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(args.out), json.dumps(result, indent=1), overwrite=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
