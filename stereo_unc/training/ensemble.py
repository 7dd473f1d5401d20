"""Fit the refinement ensemble of a cue-head hybrid (stereo_unc.models.hybrid.HybridConfig.members): the members
whose disagreement is the epistemic variance (stereo_unc.mogel_maps.ensemble_split).

    python -m stereo_unc.training.ensemble --root REAL_DEV --work DIR --out W.pt [--base default] [--members 2]
        [--steps 300] [--corrupt noise:1,noise:2,noise:3] [--consistency W] [--threads N] [--overwrite]

1. Cache (resumable, ``DIR/cache``): every real-dev *training* scene (stereo_unc.training.realdev.split) and its
   ``--corrupt`` copies (stereo_unc.classical.corrupt: ``noise:S`` is the reference camera's Poisson-Gaussian
   sensor noise at severity S) through the base model, keeping the refinement U-Net's input maps, the SGBM prior
   and the GT (stereo_unc.training.cue_fit.cache_scene with ``refine_inputs``; KITTI at 192 px, as the benchmarks
   score it).
2. Fit each member i (seed i + 1): a copy of the base refinement, fine-tuned for ``--steps`` Adam steps on a
   bootstrap of the cached scenes (as many draws with replacement as there are scenes), with the loss of
   stereo_unc.training.adapt_refine (smooth-L1 of gamma to the GT on 192x384 crops). No selection: a member is
   its last step. Resumable per member (``DIR/member{i}.ckpt``). With ``--consistency W`` > 0 the bootstrap draws
   scenes, each crop is taken at the same place from the clean scene and one of its noisy copies, the GT loss is
   the mean over both, and ``W`` times a difference-consistency term is added: smooth-L1 between the member's
   deviation from the base refinement on the noisy crop, ``gamma_m(noisy) - gamma_r(noisy)``, and the same
   deviation on the clean crop (held fixed). The members then differ from the refinement, and so from each other,
   by what the scene leaves open, not by how each of them responds to the noise.
3. Write ``W.pt``: the base weights with the members (``members.{i}.*``) and ``members = N`` in its config; the
   base's own networks, calibration and outputs other than the split are unchanged.

Sensor noise is in the members' data on purpose: what they were trained on they agree on, so noise stays in the
aleatoric part (the consistency term makes that hold at each noise level they saw); content and conditions they
did not see (other image sizes, no colour, another camera) make them disagree. The bootstrap and the seeds make
the members differ where the data leaves the answer open.
"""

from __future__ import annotations

import argparse
import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

#: the corruptions of the training scenes that the members also see (stereo_unc.classical.corrupt)
CORRUPT = ("noise:1", "noise:2", "noise:3")


@dataclass(frozen=True)
class MemberConfig:
    """How each member is fine-tuned (crops and loss as stereo_unc.training.adapt_refine.RefineConfig)."""

    steps: int = 300
    lr: float = 1e-4
    batch: int = 4
    crop_h: int = 192
    crop_w: int = 384
    #: weight of the difference-consistency term between a noisy copy and its clean scene (0: none; module docstring)
    consistency: float = 0.0


def cache_scenes(root: str | Path, out_dir: str | Path, base: str = "default", corruptions: Sequence[str] = CORRUPT,
                 log: Callable[[str], None] = print) -> list[Path]:
    """Step 1 of the module docstring: one npz per training scene and corrupted copy under ``out_dir`` (existing
    files are kept); returns their paths."""
    from stereo_unc.inference.predictor import Predictor
    from stereo_unc.training.adapt import base_model, unblended
    from stereo_unc.training.cue_fit import cache_copy, cached_copy_path
    from stereo_unc.training.realdev import split
    from stereo_unc.weights import LoadedWeights

    lw, model = base_model(base)
    pr = Predictor(loaded=LoadedWeights(unblended(model), "ensemble-cache", lw.sha256, lw.name))
    paths = []
    for corr in (None, *corruptions):
        for sc in split(root)["train"]:
            paths.append(cached_copy_path(Path(out_dir), sc, corr))
            cache_copy(pr, sc, corr, paths[-1], log, refine_inputs=True)
    return paths


def load_scenes(paths: Sequence[Path]) -> list[Any]:
    """The cached scenes with only what the refinement trains on (the cue maps dropped)."""
    from stereo_unc.training.cue_fit import load_cached

    out = []
    for p in paths:
        s = load_cached(p)
        s.cues = np.zeros((0,), np.float16)
        out.append(s)
    return out


def scene_copies(scenes: Sequence[Any]) -> dict[str, dict[str, Any]]:
    """The cached scenes grouped by scene: ``{name: {"clean": s, "noise:1": s, ...}}`` (a cached name is
    ``NAME`` or ``NAME@CORRUPTION``)."""
    groups: dict[str, dict[str, Any]] = {}
    for s in scenes:
        base, _, corr = s.name.partition("@")
        groups.setdefault(base, {})[corr.replace("-", ":") or "clean"] = s
    return groups


def paired_batch(groups: dict[str, dict[str, Any]], names: Sequence[str], rng: np.random.Generator,
                 cfg: MemberConfig) -> tuple[torch.Tensor, ...]:
    """``cfg.batch`` crops of random scenes among ``names``, each at the same place in the clean scene and in one
    random copy of it: (inputs, d0) of the clean crops, (inputs, d0) of the copies, and the GT [B,1,h,w]; a scene
    smaller than the crop is cropped to its own size (then the batch is one crop)."""
    from stereo_unc.training.data import crop_origin

    cols: list[list[np.ndarray]] = [[], [], [], [], []]
    for _ in range(cfg.batch):
        g = groups[names[int(rng.integers(len(names)))]]
        copies = sorted(k for k in g if k != "clean")
        if "clean" not in g or not copies:
            raise ValueError("the consistency term needs each scene's clean copy and at least one corrupted copy")
        c, n = g["clean"], g[copies[int(rng.integers(len(copies)))]]
        hh, ww = c.d0.shape
        ch, cw = min(cfg.crop_h, hh), min(cfg.crop_w, ww)
        y0, x0 = crop_origin(np.isfinite(c.gt), ch, cw, rng)
        rows, cols_ = slice(y0, y0 + ch), slice(x0, x0 + cw)
        for i, a in enumerate((c.refine_in[:, rows, cols_].astype(np.float32), c.d0[rows, cols_],
                               n.refine_in[:, rows, cols_].astype(np.float32), n.d0[rows, cols_], c.gt[rows, cols_])):
            cols[i].append(a)
        if (ch, cw) != (cfg.crop_h, cfg.crop_w):
            break
    xc, dc, xn, dn, gt = (torch.from_numpy(np.stack(a)) for a in cols)
    return xc, dc[:, None], xn, dn[:, None], gt[:, None]


def consistency_loss(member: Any, base: Any, batch: tuple[torch.Tensor, ...], weight: float) -> torch.Tensor:
    """The member's loss on a :func:`paired_batch` (module docstring): the mean GT loss of the clean and the noisy
    crops plus ``weight`` times smooth-L1 between its deviation from ``base``'s refinement on the noisy crops and
    that on the clean crops (held fixed)."""
    from stereo_unc.training.adapt_refine import crop_gamma, gt_loss

    xc, dc, xn, dn, gt = batch
    gc, gn = crop_gamma(member, xc, dc), crop_gamma(member, xn, dn)
    with torch.no_grad():
        rc, rn = crop_gamma(base, xc, dc), crop_gamma(base, xn, dn)
    fit = 0.5 * (gt_loss(gc, gt) + gt_loss(gn, gt))
    return fit + weight * F.smooth_l1_loss(gn - rn, (gc - rc).detach())


def fit_member(model: Any, scenes: Sequence[Any], seed: int, cfg: MemberConfig, ckpt: Path,
               log: Callable[[str], None] | None = None) -> dict[str, torch.Tensor]:
    """Step 2 of the module docstring for one member: the fine-tuned copy of ``model.refine``'s state."""
    from stereo_unc.training.adapt_refine import RefineConfig, crop_batch, crop_loss
    from stereo_unc.training.resumable import run_fit

    m = copy.deepcopy(model).train()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(m.refine.parameters(), lr=cfg.lr)
    if cfg.consistency > 0:
        groups = scene_copies(scenes)
        names = sorted(groups)
        drawn = [names[int(i)] for i in rng.integers(0, len(names), len(names))]
        base = copy.deepcopy(model).eval()

        def loss(step: int) -> torch.Tensor:
            return consistency_loss(m, base, paired_batch(groups, drawn, rng, cfg), cfg.consistency)
    else:
        boot = [scenes[int(i)] for i in rng.integers(0, len(scenes), len(scenes))]
        rc = RefineConfig(lr=cfg.lr, batch=cfg.batch, crop_h=cfg.crop_h, crop_w=cfg.crop_w, seed=seed)

        def loss(step: int) -> torch.Tensor:
            return crop_loss(m, *crop_batch(boot, rng, rc))

    plan = f"member seed {seed} {cfg} {len(scenes)} scenes"
    run_fit(m.refine, opt, rng, loss, None, max_steps=cfg.steps, budget_s=float("inf"), select_every=cfg.steps,
            ckpt=ckpt, plan=plan, phase=f"member {seed}", log=log)
    return {n: v.detach().clone() for n, v in m.refine.state_dict().items()}


def write_ensemble(base: str, members: Sequence[dict[str, torch.Tensor]], out: Path, meta: dict[str, Any]) -> str:
    """Step 3 of the module docstring; returns the sha256 of ``out`` (which must load strictly)."""
    from stereo_unc.io.checkpoint import load_safely, save_atomic
    from stereo_unc.weights import _build_from_ours, get_record, sha256_file

    path = Path(base) if Path(base).is_file() else get_record(base).installed_path
    if path is None:
        raise FileNotFoundError(f"weights {base!r} are not installed")
    obj = load_safely(path)  # a base with members already: they are replaced
    state = {n: v for n, v in obj["state_dict"].items() if not n.startswith("members.")}
    for i, sd in enumerate(members):
        state.update({f"members.{i}.{n}": v.contiguous() for n, v in sd.items()})
    obj = {**obj, "state_dict": state, "model_config": {**obj["model_config"], "members": len(members)},
           "meta": {**dict(obj.get("meta") or {}), "ensemble": meta}}
    _build_from_ours(obj, str(out))  # must load strictly
    save_atomic(obj, out)
    return sha256_file(out)


def build(root: str | Path, work: str | Path, out: str | Path, base: str = "default", n_members: int = 2,
          cfg: MemberConfig = MemberConfig(), corruptions: Sequence[str] = CORRUPT,
          log: Callable[[str], None] = print) -> dict[str, Any]:
    """Steps 1-3 of the module docstring; returns what the weights record's ``[training]`` entry needs."""
    from stereo_unc.training.adapt import base_model

    work = Path(work)
    t0 = time.time()
    paths = cache_scenes(root, work / "cache", base, corruptions, log)
    scenes = load_scenes(paths)
    _, model = base_model(base)
    members = []
    for i in range(n_members):
        t = time.time()
        members.append(fit_member(model, scenes, i + 1, cfg, work / f"member{i}.ckpt", log))
        log(f"member {i} fitted in {(time.time() - t) / 60:.1f} min")
    names = sorted({s.name.partition("@")[0] for s in scenes})
    meta = {"members": n_members, "seeds": list(range(1, n_members + 1)), "steps": cfg.steps, "lr": cfg.lr,
            "batch": cfg.batch, "crop": [cfg.crop_h, cfg.crop_w], "corruptions": list(corruptions),
            "consistency": cfg.consistency,
            "scenes": names, "cached_scenes": len(scenes)}
    sha = write_ensemble(base, members, Path(out), meta)
    log(f"wrote {out} (sha256 {sha}) in {(time.time() - t0) / 60:.1f} min")
    return {**meta, "sha256": sha}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m stereo_unc.training.ensemble", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", required=True, help="the real-dev data root (its training split is used)")
    ap.add_argument("--work", required=True, help="folder for the cache and the members' checkpoints")
    ap.add_argument("--out", required=True, help="the weights file to write")
    ap.add_argument("--base", default="default")
    ap.add_argument("--members", type=int, default=2)
    ap.add_argument("--steps", type=int, default=MemberConfig.steps)
    ap.add_argument("--lr", type=float, default=MemberConfig.lr)
    ap.add_argument("--corrupt", default=",".join(CORRUPT), help="corrupted copies of the training scenes")
    ap.add_argument("--consistency", type=float, default=MemberConfig.consistency,
                    help="weight of the difference-consistency term between noisy copies and their scenes (0: none)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    a = ap.parse_args(argv)
    if Path(a.out).exists() and not a.overwrite:
        raise SystemExit(f"error: {a.out} exists (use --overwrite to replace it)")
    if not Path(a.root).is_dir():
        raise SystemExit(f"error: --root {a.root} is not a directory")
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.consistency < 0:
        raise SystemExit(f"error: --consistency must be >= 0, got {a.consistency}")
    res = build(a.root, a.work, a.out, a.base, a.members,
                MemberConfig(steps=a.steps, lr=a.lr, consistency=a.consistency),
                [c for c in a.corrupt.split(",") if c])
    print(res)


if __name__ == "__main__":
    main()
