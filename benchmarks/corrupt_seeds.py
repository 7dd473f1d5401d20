"""How much a --corrupt worst case depends on the noise draw: chosen validation scenes under the benchmark's draw
and three more (sample name + "#1".."#3" as the seed), EPE of the default over SGBM's, as realdev_eval.py scores
it (KITTI at max_disp 192, Middlebury with the coarse range).

    python benchmarks/corrupt_seeds.py [--case 000040_10:dark:4 ...] [--root ../shared/data/real-dev]
"""

from __future__ import annotations

import argparse
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CASES = ("000040_10:dark:4", "000040_10:dark:5", "000016_10:dark:5", "Baby3:dark:3", "Baby3:noise:5")


def main() -> None:
    from realdev_eval import epe

    from stereo_unc.evaluation.corrupt import parse_corruptions
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.realdev import split

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", action="append", default=None, help="SCENE:CORRUPTION[:SEVERITY]")
    ap.add_argument("--root", default=str(ROOT.parent / "shared" / "data" / "real-dev"))
    a = ap.parse_args()
    val = {s.name: s for s in split(a.root)["val"]}
    model, sgbm = Predictor("default"), Predictor("sgbm")
    for case in a.case or CASES:
        name, spec = case.split(":", 1)
        s = val[name]
        left, right, gt = s.load()
        corr = parse_corruptions(spec)[0]
        md = 192 if s.kind == "kitti" else None

        ratios = []
        for seed in ("", "#1", "#2", "#3"):
            lc, rc = corr.apply(left, right, f"{s.kind}/{name}{seed}")
            ratios.append(epe(model.predict(lc, rc, max_disp=md), gt) / epe(sgbm.predict(lc, rc, max_disp=md), gt))
        print(f"{name} {spec}: benchmark draw {ratios[0]:.2f}, other draws "
              + " / ".join(f"{r:.2f}" for r in ratios[1:]), flush=True)


if __name__ == "__main__":
    main()
