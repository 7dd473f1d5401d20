"""Rerun of the paper's Table 1 (UCI regression: RMSE and NLL) for MC dropout, deep ensembles, DER and MoG-EL.

Protocol (shared/data/README.md, Hernandez-Lobato & Adams 2015): random 90/10 train/test splits (20; 5 for
Protein), features and target standardised on the training split, one hidden layer of 50 ReLU units (100 for
Protein), RMSE and NLL in the original target units, mean +- standard error over splits.

All methods share the network body, optimiser (Adam, lr 1e-3, batch 128) and step budget: 100 epochs clipped
to [300, 1000] steps (Config.steps; a first try with [1500, 5000] overfitted the small sets badly and would have
run for well over an hour at one thread on this shared machine):
* MC dropout: dropout 0.05 after the hidden layer, heteroscedastic Gaussian head, 50 test-time samples; the
  predictive distribution is the equal-weight mixture of the sampled Gaussians.
* Deep ensemble: 5 independently initialised heteroscedastic Gaussian nets (no adversarial training),
  predictive = equal-weight mixture of the 5 Gaussians. The 5 members are trained side by side as one batched net.
* DER: MoG-EL with K = 1 (its loss is exactly Deep Evidential Regression's; see tests/test_mogel.py), lambda.
* MoG-EL: K picked from the K grid by the mixture NLL on a held-out 20 % of the training data of the data
  set's first split (a net per candidate K trained on the other 80 %; ``--k-select each`` repeats this on every
  split), then trained on each whole training split with that K.
Evidential NLL is the predictive Student-t (mixture) NLL (stereo_unc.mogel.mixture_nll).

Usage: python benchmarks/uci.py [--quick] [--threads 1] [--out benchmarks/results]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from stereo_unc import mogel
from stereo_unc.errors import DatasetError, OptionError
from stereo_unc.io.atomic import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "uci"
DATASETS = ["boston", "concrete", "energy", "kin8nm", "naval", "power", "protein", "wine", "yacht"]
METHODS = ["dropout", "ensemble", "der", "mogel"]

#: The paper's Table 1 (mog-el-stereo.tex, table "edl_toy"), columns dropout, ensembles, EL, MoG-EL.
#: (mean, standard error). Checked against the .tex by tests/test_uci_quick.py.
PAPER: dict[str, dict[str, dict[str, tuple[float, float]]]] = {
    "boston": {"rmse": {"dropout": (2.97, 0.19), "ensemble": (3.28, 1.00), "der": (3.06, 0.16),
                        "mogel": (2.95, 0.24)},
               "nll": {"dropout": (2.46, 0.06), "ensemble": (2.41, 0.25), "der": (2.35, 0.06),
                       "mogel": (2.31, 0.07)}},
    "concrete": {"rmse": {"dropout": (5.23, 0.12), "ensemble": (6.03, 0.58), "der": (5.85, 0.15),
                          "mogel": (5.78, 0.11)},
                 "nll": {"dropout": (3.04, 0.02), "ensemble": (3.06, 0.18), "der": (3.01, 0.02),
                         "mogel": (3.00, 0.00)}},
    "energy": {"rmse": {"dropout": (1.66, 0.04), "ensemble": (2.09, 0.29), "der": (2.06, 0.10),
                        "mogel": (2.02, 0.12)},
               "nll": {"dropout": (1.99, 0.02), "ensemble": (1.38, 0.22), "der": (1.39, 0.06),
                       "mogel": (1.38, 0.04)}},
    "kin8nm": {"rmse": {"dropout": (0.10, 0.00), "ensemble": (0.09, 0.00), "der": (0.09, 0.00),
                        "mogel": (0.10, 0.00)},
               "nll": {"dropout": (-0.95, 0.01), "ensemble": (-1.20, 0.02), "der": (-1.24, 0.01),
                       "mogel": (-1.23, 0.01)}},
    "naval": {"rmse": {"dropout": (0.01, 0.00), "ensemble": (0.00, 0.00), "der": (0.00, 0.00),
                       "mogel": (0.00, 0.00)},
              "nll": {"dropout": (-3.80, 0.01), "ensemble": (-5.63, 0.05), "der": (-5.73, 0.07),
                      "mogel": (-5.71, 0.05)}},
    "power": {"rmse": {"dropout": (4.02, 0.04), "ensemble": (4.11, 0.17), "der": (4.23, 0.09),
                       "mogel": (4.21, 0.11)},
              "nll": {"dropout": (2.80, 0.01), "ensemble": (2.79, 0.04), "der": (2.81, 0.07),
                      "mogel": (2.90, 0.05)}},
    "protein": {"rmse": {"dropout": (4.36, 0.01), "ensemble": (4.71, 0.06), "der": (4.64, 0.03),
                         "mogel": (4.67, 0.00)},
                "nll": {"dropout": (2.89, 0.00), "ensemble": (2.83, 0.02), "der": (2.63, 0.00),
                        "mogel": (2.61, 0.00)}},
    "wine": {"rmse": {"dropout": (0.62, 0.01), "ensemble": (0.64, 0.04), "der": (0.61, 0.02),
                      "mogel": (0.62, 0.00)},
             "nll": {"dropout": (0.93, 0.01), "ensemble": (0.94, 0.12), "der": (0.89, 0.05),
                     "mogel": (0.90, 0.07)}},
    "yacht": {"rmse": {"dropout": (1.11, 0.09), "ensemble": (1.58, 0.48), "der": (1.57, 0.56),
                       "mogel": (1.57, 0.54)},
              "nll": {"dropout": (1.55, 0.03), "ensemble": (1.18, 0.21), "der": (1.03, 0.19),
                      "mogel": (1.01, 0.18)}},
}  # fmt: skip


@dataclass
class Config:
    """Budget and hyper-parameters shared by all methods."""

    steps_min: int = 300
    steps_max: int = 1000
    epochs: int = 100
    batch: int = 128
    lr: float = 1e-3
    lam: float = 0.01
    dropout: float = 0.05
    mc_samples: int = 50
    members: int = 5
    k_grid: tuple[int, ...] = (2, 5, 10, 20)

    def steps(self, n_train: int) -> int:
        """Optimiser steps for ``n_train`` rows: ``epochs`` epochs of ``batch``, clipped to [min, max]."""
        return int(min(self.steps_max, max(self.steps_min, math.ceil(self.epochs * n_train / self.batch))))


class BatchedMLP(torch.nn.Module):
    """``M`` independent one-hidden-layer ReLU nets evaluated together (ensembles); ``M = 1`` otherwise."""

    def __init__(self, n_in: int, hidden: int, n_out: int, members: int = 1, dropout: float = 0.0) -> None:
        super().__init__()
        self.w1 = torch.nn.Parameter(torch.empty(members, n_in, hidden))
        self.b1 = torch.nn.Parameter(torch.zeros(members, 1, hidden))
        self.w2 = torch.nn.Parameter(torch.empty(members, hidden, n_out))
        self.b2 = torch.nn.Parameter(torch.zeros(members, 1, n_out))
        for w, fan_in in ((self.w1, n_in), (self.w2, hidden)):
            bound = 1.0 / math.sqrt(fan_in)
            torch.nn.init.uniform_(w, -bound, bound)  # PyTorch's default Linear initialisation
            torch.nn.init.uniform_(self.b1 if w is self.w1 else self.b2, -bound, bound)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, mc: bool = False) -> torch.Tensor:
        """``x`` [N, n_in] -> [M, N, n_out]; dropout active in training or when ``mc``."""
        h = torch.relu(torch.baddbmm(self.b1, x.expand(self.w1.shape[0], -1, -1), self.w1))
        if self.dropout > 0:
            h = torch.nn.functional.dropout(h, self.dropout, training=self.training or mc)
        return torch.baddbmm(self.b2, h, self.w2)


def _gauss_nll(out: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-row Gaussian NLL of a (mean, softplus variance) head; ``out`` [..., 2], ``y`` [...]."""
    var = torch.nn.functional.softplus(out[..., 1]) + 1e-6
    return 0.5 * (math.log(2 * math.pi) + torch.log(var) + (y - out[..., 0]) ** 2 / var)


def _train(net: BatchedMLP, loss_fn, x: torch.Tensor, y: torch.Tensor, cfg: Config, gen: torch.Generator) -> None:  # noqa: ANN001
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    net.train()
    n = x.shape[0]
    steps = cfg.steps(n)
    perm = torch.randperm(n, generator=gen)
    pos = 0
    for _ in range(steps):
        if pos + cfg.batch > n:
            perm = torch.randperm(n, generator=gen)
            pos = 0
        idx = perm[pos : pos + cfg.batch]
        pos += cfg.batch
        opt.zero_grad(set_to_none=True)
        loss_fn(net(x[idx]), y[idx]).backward()
        opt.step()
    net.eval()


def _mixture_gauss_eval(means: torch.Tensor, var: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Equal-weight Gaussian mixture over axis 0: (predictive mean [N], NLL per row [N]), standardised."""
    logp = -0.5 * (math.log(2 * math.pi) + torch.log(var) + (y - means) ** 2 / var)
    nll = -(torch.logsumexp(logp, 0) - math.log(means.shape[0]))
    return means.mean(0), nll


def fit_predict(
    method: str,
    xtr: torch.Tensor,
    ytr: torch.Tensor,
    xte: torch.Tensor,
    yte: torch.Tensor,
    hidden: int,
    cfg: Config,
    seed: int,
    K: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:  # noqa: N803
    """Train ``method`` on standardised data; return (prediction [N_te], NLL per test row [N_te])."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    d = xtr.shape[1]
    if method in ("der", "mogel"):
        k = 1 if method == "der" else K
        net = BatchedMLP(d, hidden, mogel.num_raw_channels(k))
        _train(net, lambda o, t: mogel.loss(mogel.activate(o[0], k), t, None, cfg.lam), xtr, ytr, cfg, gen)
        with torch.no_grad():
            params = mogel.activate(net(xte)[0], k)
            return params.gamma[:, 0], mogel.mixture_nll(params, yte)
    if method == "ensemble":
        net = BatchedMLP(d, hidden, 2, members=cfg.members)
        _train(net, lambda o, t: _gauss_nll(o, t).mean(0).sum(), xtr, ytr, cfg, gen)
        with torch.no_grad():
            out = net(xte)
    elif method == "dropout":
        net = BatchedMLP(d, hidden, 2, dropout=cfg.dropout)
        _train(net, lambda o, t: _gauss_nll(o, t).mean(), xtr, ytr, cfg, gen)
        with torch.no_grad():
            out = torch.cat([net(xte, mc=True) for _ in range(cfg.mc_samples)], 0)
    else:
        raise OptionError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    var = torch.nn.functional.softplus(out[..., 1]) + 1e-6
    return _mixture_gauss_eval(out[..., 0], var, yte)


def load(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Features and target of one UCI set from shared/data/uci/<name>.csv (header row, target last)."""
    path = DATA / f"{name}.csv"
    if not path.is_file():
        raise DatasetError(f"UCI data set not found: {path}")
    arr = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 2:
        raise DatasetError(f"{path}: expected a header and at least two numeric columns")
    return arr[:, :-1], arr[:, -1]


def _standardise(tr: np.ndarray, te: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    mu = tr.mean(0)
    sd = tr.std(0)
    sd = np.where(sd > 0, sd, 1.0)  # constant columns (Naval) stay constant
    return (tr - mu) / sd, (te - mu) / sd, mu, sd


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a)).to(torch.float32)


def select_k(xtr: np.ndarray, ytr: np.ndarray, hidden: int, cfg: Config, seed: int) -> tuple[int, dict[int, float]]:
    """Pick MoG-EL's K by the mean mixture NLL on a held-out 20 % of the (standardised) training split."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(ytr))
    n_val = max(1, len(ytr) // 5)
    va, tr = perm[:n_val], perm[n_val:]
    scores: dict[int, float] = {}
    for k in cfg.k_grid:
        _, nll = fit_predict("mogel", _t(xtr[tr]), _t(ytr[tr]), _t(xtr[va]), _t(ytr[va]), hidden, cfg, seed, K=k)
        scores[k] = float(nll.mean())
    best = min(scores, key=lambda k: (scores[k], k))
    return best, scores


def run_dataset(name: str, n_splits: int, cfg: Config, log, k_select: str = "first") -> dict:  # noqa: ANN001
    """All methods on all splits of one data set; per-split metrics in original target units."""
    x, y = load(name)
    hidden = 100 if name == "protein" else 50
    n = len(y)
    n_test = int(round(0.1 * n))
    per: dict[str, dict[str, list[float]]] = {m: {"rmse": [], "nll": []} for m in METHODS}
    ks: list[int] = []
    k_scores: list[dict[int, float]] = []
    for split in range(n_splits):
        rng = np.random.default_rng(split)
        perm = rng.permutation(n)
        te, tr = perm[:n_test], perm[n_test:]
        xtr, xte, _, _ = _standardise(x[tr], x[te])
        ytr_s, yte_s, ymu, ysd = _standardise(y[tr, None], y[te, None])
        ytr_s, yte_s, ymu, ysd = ytr_s[:, 0], yte_s[:, 0], float(ymu[0]), float(ysd[0])
        if split == 0 or k_select == "each":
            k_best, scores = select_k(xtr, ytr_s, hidden, cfg, seed=10_000 + split)
            k_scores.append(scores)
        ks.append(k_best)
        for mi, method in enumerate(METHODS):
            pred, nll = fit_predict(
                method, _t(xtr), _t(ytr_s), _t(xte), _t(yte_s), hidden, cfg, seed=100 * split + mi, K=k_best
            )
            pred_o = pred.double().numpy() * ysd + ymu
            rmse = float(np.sqrt(np.mean((pred_o - y[te]) ** 2)))
            nll_o = float(nll.double().mean()) + math.log(ysd)
            per[method]["rmse"].append(rmse)
            per[method]["nll"].append(nll_o)
        log(
            f"  {name} split {split + 1}/{n_splits}: K={k_best} "
            + " ".join(f"{m}={per[m]['rmse'][-1]:.3f}/{per[m]['nll'][-1]:.3f}" for m in METHODS)
        )
    summary = {
        m: {
            metric: {
                "mean": float(np.mean(v)),
                "se": float(np.std(v, ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan"),
                "per_split": v,
            }
            for metric, v in per[m].items()
        }
        for m in METHODS
    }
    return {
        "n": n,
        "hidden": hidden,
        "splits": n_splits,
        "k_selected": ks,
        "k_val_nll": [{str(k): s for k, s in sc.items()} for sc in k_scores],
        "methods": summary,
    }


def _fmt(mean: float, se: float) -> str:
    return f"{mean:.2f} ± {se:.2f}" if math.isfinite(se) else f"{mean:.2f}"


def render_markdown(res: dict) -> str:
    """Markdown table of ours vs the paper's numbers, plus run metadata."""
    lines = [
        "# UCI regression benchmark (paper Table 1 rerun)",
        "",
        f"Command: `{res['command']}`  ",
        f"Wall time: {res['wall_s']:.0f} s ({res['threads']} thread(s)); quick={res['quick']}  ",
        f"Budget: {res['config']}  ",
        "Each cell: ours (paper). RMSE and NLL in original target units, mean ± standard error over splits.",
        f"MoG-EL K: picked by validation NLL on 20 % of the training split (k_select={res['k_select']}); "
        "the K used on each split is listed.",
        "",
    ]
    for metric in ("rmse", "nll"):
        lines += [
            f"## {metric.upper()}",
            "",
            "| data set | splits | " + " | ".join(METHODS) + " | MoG-EL K |",
            "|---|---|" + "---|" * len(METHODS) + "---|",
        ]
        for name, d in res["datasets"].items():
            cells = []
            for m in METHODS:
                ours = d["methods"][m][metric]
                pm, ps = PAPER[name][metric][m]
                cells.append(f"{_fmt(ours['mean'], ours['se'])} ({pm:.2f} ± {ps:.2f})")
            kk = ",".join(str(k) for k in d["k_selected"])
            lines.append(f"| {name} | {d['splits']} | " + " | ".join(cells) + f" | {kk} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two small sets, two splits, a short budget (< 1 min)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--datasets", default=None, help="comma-separated subset of " + ",".join(DATASETS))
    ap.add_argument("--splits", type=int, default=None, help="override the number of splits")
    ap.add_argument(
        "--k-select",
        choices=["first", "each"],
        default="first",
        help="select MoG-EL's K on the first split only (default) or on every split",
    )
    ap.add_argument("--steps-min", type=int, default=None)
    ap.add_argument("--steps-max", type=int, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, args.threads))
    cfg = Config()
    names = DATASETS
    if args.quick:
        cfg = Config(steps_min=150, steps_max=150, k_grid=(2, 5), mc_samples=20)
        names = ["yacht", "boston"]
    if args.steps_min is not None:
        cfg.steps_min = args.steps_min
    if args.steps_max is not None:
        cfg.steps_max = args.steps_max
    if args.datasets:
        names = [s.strip() for s in args.datasets.split(",") if s.strip()]
        bad = [s for s in names if s not in DATASETS]
        if bad:
            raise OptionError(f"unknown UCI data set(s) {', '.join(bad)}; known: {', '.join(DATASETS)}")
    t0 = time.time()

    def log(msg: str) -> None:
        print(f"[{time.time() - t0:7.1f}s] {msg}", flush=True)

    res: dict = {
        "command": "python benchmarks/uci.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "quick": args.quick,
        "threads": args.threads,
        "k_select": args.k_select,
        "config": cfg.__dict__ | {"k_grid": list(cfg.k_grid)},
        "datasets": {},
    }
    for name in names:
        n_splits = args.splits or (2 if args.quick else (5 if name == "protein" else 20))
        log(f"{name}: {n_splits} splits")
        res["datasets"][name] = run_dataset(name, n_splits, cfg, log, args.k_select)
        res["datasets"][name]["paper"] = PAPER[name]
        res["wall_s"] = time.time() - t0
        args.out.mkdir(parents=True, exist_ok=True)
        atomic_write_text((args.out / "uci.json"), json.dumps(res, indent=1), overwrite=True)
        atomic_write_text((args.out / "uci.md"), render_markdown(res), overwrite=True)
    res["wall_s"] = time.time() - t0
    atomic_write_text((args.out / "uci.json"), json.dumps(res, indent=1), overwrite=True)
    md = render_markdown(res)
    atomic_write_text((args.out / "uci.md"), md, overwrite=True)
    print(md)
    log(f"wrote {args.out / 'uci.md'} and uci.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
