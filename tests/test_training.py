import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stereo_unc.training.config import load_config
from stereo_unc.training.loop import train

TINY = ["data.height=64", "data.width=96", "data.max_disp=16", "optim.batch=1", "data.workers=0",
        "data.val_size=0", "model.config.K=3", "model.config.width=8", "model.config.levels=3",
        "run.log_every=1", "run.threads=1", "optim.warmup=2"]


def _state(run: Path) -> dict:
    return torch.load(run / "last.pt", weights_only=True)


def test_resume_is_exact(tmp_path):
    cfg = load_config("hybrid-sgbm", TINY + ["run.max_steps=4"])
    train(cfg, tmp_path / "a", log=lambda m: None)
    cfg2 = load_config("hybrid-sgbm", TINY + ["run.max_steps=2"])
    train(cfg2, tmp_path / "b", log=lambda m: None)
    assert _state(tmp_path / "b")["step"] == 2
    train(cfg2, tmp_path / "b", log=lambda m: None)  # resumes from step 2
    a, b = _state(tmp_path / "a"), _state(tmp_path / "b")
    assert a["step"] == b["step"] == 4
    for k in a["state_dict"]:
        assert torch.equal(a["state_dict"][k], b["state_dict"][k]), k
    log = [json.loads(x) for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    rec = [r for r in log if r["kind"] == "train"][-1]
    for key in ("l1", "mog", "mog_nll", "mog_reg", "lr", "samples_per_s", "pi", "entropy"):
        assert key in rec
    assert len(rec["pi"]) == 3 and abs(sum(rec["pi"]) - 1) < 1e-4
    json.loads(_state(tmp_path / "b")["train_config"])


def test_validation_metrics_logged(tmp_path):
    cfg = load_config("hybrid-sgbm", TINY + ["run.max_steps=2", "data.val_size=2", "run.val_every=2"])
    out = train(cfg, tmp_path / "v", log=lambda m: None)
    for k in ("epe", "bad3", "ause_epe_epistemic", "ause_bad3_total", "nll"):
        assert k in out["val"]


def test_unknown_override_is_an_error():
    from stereo_unc.errors import OptionError

    with pytest.raises(OptionError):
        load_config("hybrid-sgbm", ["optim.nope=1"])


def test_run_dir_named_like_a_bundled_config_does_not_shadow_it(tmp_path, monkeypatch):
    (tmp_path / "hybrid-sgbm-fill").mkdir()  # e.g. --run-dir hybrid-sgbm-fill, then --config hybrid-sgbm-fill
    monkeypatch.chdir(tmp_path)
    cfg = load_config("hybrid-sgbm-fill")
    assert cfg["model"]["config"]["fill_features"] is True and cfg["model"]["config"]["sgbm_pad"] is True


def test_torchrun_two_cpu_processes_identical_weights(tmp_path):
    args = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533",
            "-m", "stereo_unc", "train", "--config", "hybrid-sgbm", "--run-dir", str(tmp_path / "ddp"),
            "--max-steps", "2", "--json", str(tmp_path / "summary.json")]
    for o in TINY:
        args += ["--set", o]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(args, capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["ranks_identical"] is True
    assert _state(tmp_path / "ddp")["step"] == 2


def test_stop_request_first_signal_flags_second_raises():
    import signal as sig

    from stereo_unc.training.loop import StopRequest

    before = sig.getsignal(sig.SIGTERM)
    with StopRequest() as stop:
        assert not stop.stop(1, torch.device("cpu"))
        os.kill(os.getpid(), sig.SIGTERM)
        assert stop.stop(1, torch.device("cpu")) and stop.signum == sig.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), sig.SIGINT)
    assert sig.getsignal(sig.SIGTERM) is before


def _train_then_sigterm(launcher: list[str], run: Path, summary: Path) -> tuple[list[str], dict, str, int]:
    """Start an endless tiny training run (``launcher`` + ``train ...``), SIGTERM it once 3 steps are logged.
    Returns its args, its env, its stderr and its exit code."""
    import signal as sig
    import time

    args = launcher + ["-m", "stereo_unc", "train", "--config", "hybrid-sgbm", "--run-dir", str(run),
                       "--json", str(summary)]
    for o in TINY + ["optim.total_steps=100000", "run.ckpt_minutes=1000"]:
        args += ["--set", o]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    log = run / "log.jsonl"
    t0 = time.time()
    while time.time() - t0 < 180 and (not log.exists() or len(log.read_text().splitlines()) < 3):
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        time.sleep(0.2)
    proc.send_signal(sig.SIGTERM)
    _, err = proc.communicate(timeout=180)
    return args, env, err, proc.returncode


def _last_logged_step(run: Path) -> int:
    return [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()][-1]["step"]


def test_sigterm_saves_a_checkpoint_at_the_current_step_and_resumes(tmp_path):
    run = tmp_path / "run"
    args, env, err, rc = _train_then_sigterm([sys.executable], run, tmp_path / "summary.json")
    assert rc == 130, err[-2000:]
    lines = [x for x in err.splitlines() if "interrupted" in x]
    assert len(lines) == 1 and "SIGTERM" in lines[0] and "resumes" in lines[0], err[-2000:]
    last = _last_logged_step(run)
    assert _state(run)["step"] == last >= 3  # saved at the step it stopped on (the periodic save never ran)
    assert sorted(p.name for p in run.iterdir()) == ["last.pt", "log.jsonl"]  # no temporaries
    assert json.loads((tmp_path / "summary.json").read_text())["interrupted"] == "SIGTERM"
    r = subprocess.run(args + ["--max-steps", "1"], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 6 and "exists" in r.stderr and _state(run)["step"] == last  # before training
    args[args.index("--json") + 1] = str(tmp_path / "summary2.json")
    r = subprocess.run(args + ["--max-steps", "1"], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    assert _state(run)["step"] == last + 1


def test_sigterm_to_torchrun_stops_every_rank_at_one_step(tmp_path):
    run = tmp_path / "ddp"
    launcher = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29534"]
    # torchrun's agent passes SIGTERM on to both workers (and exits 1 itself)
    _, _, err, _ = _train_then_sigterm(launcher, run, tmp_path / "summary.json")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] == "SIGTERM" and summary["ranks_identical"] is True, err[-2000:]
    assert _state(run)["step"] == summary["step"] == _last_logged_step(run) >= 3
