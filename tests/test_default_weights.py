import re
from pathlib import Path

import numpy as np

from stereo_unc.weights import default_name, get_record, load_weights, records, verify

README = Path(__file__).resolve().parents[1] / "README.md"


def test_default_is_a_shipped_verified_network():
    name = default_name()
    rec = get_record(name)
    assert rec.kind == "network" and rec.default
    assert verify(rec) == rec.sha256
    w = load_weights("default")
    assert w.model is not None and w.sha256 == rec.sha256
    assert sum(p.numel() for p in w.model.parameters()) == rec.data["params"]
    assert rec.path.stat().st_size == rec.size_bytes
    assert "command" in rec.data["recipe"] and rec.data["metrics"]


def test_every_record_parses():
    assert {"sgbm", default_name()} <= set(records())


def test_readme_python_example_runs():
    code = re.search(r"```python\n(.*?)```", README.read_text(), re.S).group(1)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 - our own README
    res = ns["res"]
    assert res.disparity.shape == (500, 741) and np.isfinite(res.epistemic).all()


def test_weights_list_prints_every_name_in_full_at_80_columns():
    import os
    import subprocess
    import sys

    env = dict(os.environ, COLUMNS="80", TERM="dumb")
    out = subprocess.run([sys.executable, "-m", "stereo_unc", "weights", "list"], capture_output=True, text=True,
                         env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    for name in records():
        assert f" {name} " in out.stdout, name  # a whole cell, not elided with '…' or folded


def test_network_records_describe_their_files_config():
    """Every shipped network record's [config] table states the model config its weights file carries."""
    for name in records():
        rec = get_record(name)
        if rec.kind != "network" or "config" not in rec.data:
            continue
        cfg = load_weights(name).model.cfg.to_dict()
        stated = rec.data["config"]
        assert {k: cfg[k] for k in stated} == stated, name
        if cfg.get("alpha_min", 1.0) != 1.0:
            assert "alpha_min" in stated, name
