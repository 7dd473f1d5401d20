"""``python -m stereo_unc.demo OUT``: write the bundled Motorcycle pair to OUT and run ``stereo-unc predict`` on it."""

from __future__ import annotations

import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    args = sys.argv[1:] if argv is None else argv
    if args and args[0] in ("-h", "--help"):
        print("usage: python -m stereo_unc.demo [OUT] [stereo-unc predict options...]\n" + (__doc__ or ""))
        return
    if args and args[0].startswith("-"):
        print(f"stereo-unc demo: error: the first argument is the output folder, got the option {args[0]!r} "
              "(predict options go after it)", file=sys.stderr)
        raise SystemExit(2)
    out = Path(args[0] if args else "out")
    extra = args[1:]
    from stereo_unc.data.samples import motorcycle
    from stereo_unc.io.images import write_png

    left, right = motorcycle()
    out.mkdir(parents=True, exist_ok=True)
    lp, rp = out / "motorcycle_left.png", out / "motorcycle_right.png"
    for p, img in ((lp, left), (rp, right)):
        if not p.exists():
            write_png(p, img)
    from stereo_unc.cli.app import main as cli

    print(f"stereo-unc predict {lp} {rp} -o {out} {' '.join(extra)}".strip(), file=sys.stderr)
    cli(["predict", str(lp), str(rp), "-o", str(out), *extra])


if __name__ == "__main__":
    main()
