"""The ``[novelty]`` table of a weights record (stereo_unc.novelty) from the images its networks were fitted on.

    python -m stereo_unc.training.novelty_fit --root ../shared/data/real-dev [--weights default]
        [--copies clean,noise:1,noise:2,noise:3] [--json OUT.json]

For every real-dev TRAINING scene (stereo_unc.training.realdev.split) under each copy (``clean``, or a corruption
spec of stereo_unc.classical.corrupt, or ``scale:F``) the left view as the weights' pipeline prepares it
(stereo_unc.classical.photometric.prepare_pair), its stereo_unc.novelty.image_statistics, and the reference
(NoveltyReference.fit) of them all. Prints the table as TOML, to go into the record; ``--json`` also writes the
per-image statistics. Validation scenes are never read.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from stereo_unc.novelty import NoveltyReference, image_statistics, log_statistics


def reference_images(root: str | Path, copies: tuple[str, ...], steps: tuple[str, ...]) -> list[dict[str, Any]]:
    """``{"scene", "copy", "statistics"}`` of the left view of every training scene under every copy, after the
    photometric ``steps``."""
    from stereo_unc.classical.photometric import prepare_pair
    from stereo_unc.training.realdev import copy_of, split

    out: list[dict[str, Any]] = []
    for scene in split(root)["train"]:
        for copy in copies:
            left, right, _ = copy_of(scene, None if copy == "clean" else copy)
            left = prepare_pair(left, right, {}, steps=steps)[0]
            out.append({"scene": f"{scene.kind}/{scene.name}", "copy": copy, "statistics": image_statistics(left)})
    return out


def table_text(ref: NoveltyReference, made_by: str) -> str:
    """The ``[novelty]`` table as TOML text, with a comment saying how it was made."""
    from stereo_unc.record_sidecar import dumps

    return f"# made by {made_by}\n" + dumps({"novelty": ref.to_table()}).lstrip("\n")


def main(argv: list[str] | None = None) -> None:
    import cv2

    from stereo_unc.inference.pipeline import pipeline_for
    from stereo_unc.weights import get_record

    ap = argparse.ArgumentParser(prog="python -m stereo_unc.training.novelty_fit", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", required=True, help="the real-dev root")
    ap.add_argument("--weights", default="default", help="the record whose pipeline prepares the views")
    ap.add_argument("--copies", default="clean,noise:1,noise:2,noise:3",
                    help="comma-separated copies of each training scene (default: those the ensemble saw)")
    ap.add_argument("--json", default=None, help="also write the per-image statistics and the table here")
    a = ap.parse_args(argv)
    if a.json and Path(a.json).exists():
        raise SystemExit(f"error: {a.json} exists; remove it or name another file")
    cv2.setNumThreads(1)
    rec = get_record(a.weights)
    steps = pipeline_for("hybrid", rec.data.get("pipeline"), "auto", f"weights {rec.name}").photometric
    copies = tuple(c.strip() for c in a.copies.split(",") if c.strip())
    rows = reference_images(a.root, copies, steps)
    ref = NoveltyReference.fit([r["statistics"] for r in rows])
    made_by = f"python -m stereo_unc.training.novelty_fit --root REAL_DEV --copies {','.join(copies)}"
    text = table_text(ref, made_by)
    print(text, end="")
    if a.json:
        from stereo_unc.io.atomic import atomic_write_text

        for r in rows:
            r["log_statistics"] = [round(float(v), 6) for v in log_statistics(r["statistics"])]
        atomic_write_text(Path(a.json), json.dumps({"table": ref.to_table(), "images": rows}, indent=1))


if __name__ == "__main__":
    main()
