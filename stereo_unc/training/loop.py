"""The training loop: one process or torchrun (DDP, gloo on CPU / nccl on CUDA), exact resume.

Everything that decides what happens at step s is a function of (config, s): the training pairs are
``derive_seed(seed, index)``, the MoG-EL pixel subset is seeded by the step. Resuming therefore needs only
model, optimiser, scheduler and the step, which the checkpoint holds.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from stereo_unc import mogel
from stereo_unc.io import checkpoint as ck
from stereo_unc.models import api
from stereo_unc.models.registry import create_model, get_entry
from stereo_unc.training.data import RealCrops, RealDevCrops, StepSampler, SyntheticStream, collate, validation_batches
from stereo_unc.training.losses import compute_losses

LAST = "last.pt"


def _lr_lambda(optim: dict[str, Any]) -> Callable[[int], float]:
    warm, total, floor = int(optim["warmup"]), int(optim["total_steps"]), float(optim["min_lr_ratio"])

    def f(step: int) -> float:
        if step < warm:
            return (step + 1) / max(1, warm)
        t = min(1.0, (step - warm) / max(1, total - warm))
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * t))

    return f


def _dist_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return rank, world, local


class StopRequest:
    """While active (a ``with`` block in the main thread), SIGTERM and SIGINT do not kill training: the loop
    finishes its step, saves a checkpoint and returns, so ``kill``, Ctrl-C or a scheduler's pre-emption signal
    loses no work. A second signal raises ``KeyboardInterrupt`` at once (nothing more is saved). The previous
    handlers come back on exit."""

    def __init__(self) -> None:
        self.signum = 0
        self._old: dict[int, Any] = {}

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGTERM, signal.SIGINT):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum:
            raise KeyboardInterrupt
        self.signum = signum

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)

    def stop(self, world: int, device: torch.device) -> bool:
        """Whether to stop now. Under DDP the signal number is all-reduced, so every rank stops at the same
        step, and reports the same signal, if any rank was signalled. The decision is the all-reduced value
        only: a signal that lands after the all-reduce (the handler runs between any two bytecodes) is seen by
        every rank at the next step, instead of stopping this rank alone while the others go on (a hang)."""
        if world > 1:
            flag = torch.tensor([float(self.signum)], device=device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            agreed = int(flag.item())
            if agreed:
                self.signum = agreed
            return bool(agreed)
        return bool(self.signum)


def _ignore_sigint(worker_id: int) -> None:
    """Data workers ignore Ctrl-C (the terminal signals the whole process group): the main process decides
    when to stop (StopRequest) and shuts them down."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _uses_sgbm(model_name: str, model_cfg: dict[str, Any]) -> bool:
    entry = get_entry(model_name)
    return entry.family == "hybrid" and model_cfg.get("prior", entry.default_config.prior) == "sgbm"


@torch.no_grad()
def validate(model: torch.nn.Module, batches: list[dict[str, torch.Tensor]], K: int | None,
             device: torch.device, max_disp: int) -> dict[str, float]:
    """EPE, bad-3 and (with heads) AUSE of epistemic / total uncertainty on the synthetic validation set."""
    from stereo_unc.evaluation.uncertainty_metrics import ause, sparsification

    model.eval()
    errs, epi, tot, nll = [], [], [], []
    for b in batches:
        b = {k: v.to(device) for k, v in b.items()}
        out = api.forward(model, b["left"], b["right"], prior_disp=b.get("prior_disp"),
                          prior_valid=b.get("prior_valid"), max_disp=max_disp)
        gt = b["disp"]
        valid = torch.isfinite(gt)
        errs.append((out["disp"] - gt)[valid].abs().cpu().numpy())
        if K and "mog_raw" in out:
            p = mogel.activate(out["mog_raw"], K)
            m = mogel.moments(p)
            epi.append(m.epistemic[valid].cpu().numpy())
            tot.append((m.epistemic + m.aleatoric)[valid].cpu().numpy())
            nll.append(mogel.mixture_nll(p, torch.where(valid, gt, out["disp"]))[valid].cpu().numpy())
    model.train()
    e = np.concatenate(errs)
    res = {"epe": float(e.mean()), "bad3": float((e > 3).mean() * 100), "bad1": float((e > 1).mean() * 100)}
    if epi:
        u_e, u_t = np.concatenate(epi), np.concatenate(tot)
        res["ause_epe_epistemic"] = ause(sparsification(e, u_e, 20, "epe"))
        res["ause_epe_total"] = ause(sparsification(e, u_t, 20, "epe"))
        res["ause_bad3_total"] = ause(sparsification(e, u_t, 20, "bad3"))
        res["nll"] = float(np.concatenate(nll).mean())
    return res


def _freeze(model: torch.nn.Module, names: list[str]) -> None:
    for prefix in names:
        hit = False
        for n, p in model.named_parameters():
            if n.startswith(prefix):
                p.requires_grad_(False)
                hit = True
        if not hit:
            from stereo_unc.errors import OptionError

            raise OptionError(f"--freeze {prefix!r} matches no parameter of the model")


def train(cfg: dict[str, Any], run_dir: str | Path, command: str = "",
          log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train (or resume, from ``run_dir/last.pt``) until ``optim.total_steps`` / ``run.max_steps`` /
    ``run.max_minutes``. Returns a summary dict (final step, last validation, paths)."""
    rank, world, local = _dist_info()
    run = cfg["run"]
    own_group = world > 1 and not dist.is_initialized()
    if own_group:
        _init_process_group("nccl" if run["device"] == "cuda" else "gloo")
    device = torch.device(f"cuda:{local}" if run["device"] == "cuda" else "cpu")
    torch.set_num_threads(max(1, int(run["threads"])))
    torch.manual_seed(int(run["seed"]))
    run_dir = Path(run_dir)
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
    name, mcfg = cfg["model"]["name"], dict(cfg["model"]["config"])
    model = create_model(name, mcfg).to(device)
    K = api.mog_k(model)
    start_step = 0
    state = None
    if (run_dir / LAST).exists():
        state = ck.load_safely(run_dir / LAST)
        model.load_state_dict(state["state_dict"])
        start_step = int(state["step"])
    elif cfg["init"]["from"]:
        from stereo_unc.weights import load_state_into

        comp = int(cfg["init"]["component"])
        load_state_into(model, cfg["init"]["from"], list(cfg["init"]["reset"]), list(cfg["init"]["copy"]),
                        component=comp if comp >= 0 else None)
    if cfg["init"]["freeze"]:
        _freeze(model, list(cfg["init"]["freeze"]))
    if world > 1:  # identical start on every rank
        for t in model.state_dict().values():
            dist.broadcast(t, 0)
    optim = cfg["optim"]
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=float(optim["lr"]), weight_decay=float(optim["weight_decay"]),
                            betas=tuple(optim["betas"]))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(optim))
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model

    with_sgbm = _uses_sgbm(name, mcfg)
    seed = int(run["seed"])
    data_cls = {"synthetic": SyntheticStream, "realdev": RealDevCrops}.get(cfg["data"]["source"], RealCrops)
    dataset = data_cls(cfg, seed, with_sgbm)
    batch = int(optim["batch"])
    workers = int(cfg["data"]["workers"])
    loader = DataLoader(dataset, batch_size=batch, sampler=StepSampler(start_step, batch, rank, world),
                        num_workers=workers, collate_fn=collate, persistent_workers=workers > 0,
                        prefetch_factor=2 if workers > 0 else None,
                        worker_init_fn=_ignore_sigint if workers > 0 else None)
    val = validation_batches(cfg, with_sgbm) if rank == 0 and int(cfg["data"]["val_size"]) > 0 else []
    max_disp = int(cfg["data"]["max_disp"])
    total = int(optim["total_steps"])
    max_steps = int(run["max_steps"]) or total
    stop_at = min(total, start_step + max_steps) if run["max_steps"] else total
    deadline = time.time() + 60 * float(run["max_minutes"]) if run["max_minutes"] else float("inf")
    log_path = run_dir / "log.jsonl"
    train_cfg_json = json.dumps(cfg, sort_keys=True)

    def save(step: int) -> None:
        if rank != 0:
            return
        ck.save_atomic({
            "format": ck.FORMAT, "model_name": name, "model_config": get_model_config(model),
            "state_dict": model.state_dict(), "step": step, "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(), "train_config": train_cfg_json, "command": command,
            "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        }, run_dir / LAST)

    def write(rec: dict[str, Any]) -> None:
        if rank == 0:
            with open(log_path, "a") as f:
                f.write(json.dumps(rec) + "\n")

    step = start_step
    last_ckpt = time.time()
    t_log, n_log = time.time(), 0
    last_val: dict[str, float] = {}
    net.train()
    it = iter(loader)
    if rank == 0:
        log(f"training {name} from step {start_step} to {stop_at} on {world} process(es), K={K}, "
            f"run dir {run_dir}")
    stop = StopRequest()
    with stop:
        while step < stop_at and time.time() < deadline and not stop.stop(world, device):
            b = {k: v.to(device) for k, v in next(it).items()}
            out = api.forward(net, b["left"], b["right"], prior_disp=b.get("prior_disp"),
                              prior_valid=b.get("prior_valid"), max_disp=max_disp) if world == 1 else \
                net(b["left"], b["right"], prior_disp=b.get("prior_disp"), prior_valid=b.get("prior_valid"),
                    max_disp=max_disp)
            terms = compute_losses(out, b, cfg["loss"], K, seed * 1_000_003 + step * 131 + rank)
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            gnorm = torch.nn.utils.clip_grad_norm_(params, float(optim["grad_clip"]))
            opt.step()
            sched.step()
            step += 1
            n_log += batch * world
            if rank == 0 and (step % int(run["log_every"]) == 0 or step == stop_at):
                dt = time.time() - t_log
                rec = {"kind": "train", "step": step, "time": time.time(), "lr": sched.get_last_lr()[0],
                       "samples_per_s": n_log / max(dt, 1e-9), "grad_norm": float(gnorm)}
                for k, v in terms.items():
                    v = v.detach()
                    rec[k] = v.tolist() if v.ndim else float(v)
                write(rec)
                t_log, n_log = time.time(), 0
            if val and (step % int(run["val_every"]) == 0):
                last_val = validate(model, val, K, device, max_disp)
                write({"kind": "val", "step": step, "time": time.time(), **last_val})
                log(f"step {step}: val " + ", ".join(f"{k} {v:.3f}" for k, v in last_val.items()))
            if time.time() - last_ckpt > 60 * float(run["ckpt_minutes"]):
                save(step)
                last_ckpt = time.time()
        save(step)
    interrupted = signal.Signals(stop.signum).name if stop.signum else None
    if val and not last_val and not interrupted:
        last_val = validate(model, val, K, device, max_disp)
        write({"kind": "val", "step": step, "time": time.time(), **last_val})
    summary: dict[str, Any] = {"step": step, "val": last_val, "checkpoint": str(run_dir / LAST), "world_size": world,
                               "interrupted": interrupted}
    if world > 1:
        digests: list[Any] = [None] * world
        dist.all_gather_object(digests, param_digest(model))
        summary["ranks_identical"] = len(set(digests)) == 1
        dist.barrier()
    if own_group:
        del net  # DDP and its reducer hold the group: drop them so destroying it frees it
        _destroy_process_group()
    return summary


def _init_process_group(backend: str) -> None:
    """``init_process_group`` (rendezvous from torchrun's environment: MASTER_ADDR/MASTER_PORT or its agent's
    store; no port is chosen here).

    ``torch.distributed.nn.functional`` is imported first: DDP imports it (through ``torch._dynamo``), and imported
    after the group exists it binds the group into its functions' default arguments (``group=group.WORLD``), so the
    group and gloo's worker threads could never be freed. They then ran into interpreter shutdown, and a worker
    dropping the last gradient all-reduce (whose thread-local state holds a Python object, the context that
    ``backward`` stashes) took the GIL during finalisation: ``terminate called without an active exception``,
    SIGABRT (exit -6) in whichever rank exited first."""
    import torch.distributed.nn.functional  # noqa: F401

    dist.init_process_group(backend)


def _destroy_process_group() -> None:
    """Free the group while the interpreter is alive: gloo's destructor joins its worker threads, so none is left
    to touch Python objects at exit (see :func:`_init_process_group`)."""
    import gc

    gc.collect()  # DDP's reference cycles
    dist.destroy_process_group()


def param_digest(model: torch.nn.Module) -> str:
    """sha256 of a module's parameters and buffers, by name."""
    import hashlib

    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def get_model_config(model: torch.nn.Module) -> dict[str, Any]:
    from stereo_unc.models.registry import model_config

    return model_config(model)
