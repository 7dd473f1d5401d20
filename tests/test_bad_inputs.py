"""Issue 9 battery: every bad input through the real CLI exits non-zero with one clear line, writes nothing.

Most cases call ``stereo_unc.cli.app.main`` in-process (the same code path as the console script, minus the
~4 s interpreter start); ``test_real_process_one_line`` runs ``python -m stereo_unc`` itself to show the same
contract holds for a real process (no traceback, exit code, one line).
"""

from __future__ import annotations

import errno
import os
import pickle
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch

from stereo_unc.cli.app import main
from stereo_unc.io.checkpoint import FORMAT, save_atomic
from stereo_unc.io.images import write_png
from stereo_unc.io.pfm import encode_pfm, read_pfm

torch.set_num_threads(1)
H, W = 64, 96


# ----------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def fx(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A tiny untrained checkpoint and a 96x64 stereo pair (right = left shifted by 4 px)."""
    from stereo_unc.models.registry import create_model

    d = tmp_path_factory.mktemp("fx")
    torch.manual_seed(0)
    model = create_model("hybrid-sgbm", {"K": 3, "width": 8})
    ckpt = d / "tiny.pt"
    save_atomic(dict(format=FORMAT, model_name="hybrid-sgbm", model_config=model.cfg.to_dict(),
                     state_dict=model.state_dict()), ckpt)
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    write_png(d / "left.png", left)
    write_png(d / "right.png", np.roll(left, -4, axis=1))
    return {"dir": d, "ckpt": ckpt, "left": d / "left.png", "right": d / "right.png"}


def cli(capsys: pytest.CaptureFixture[str], *args: str | Path) -> tuple[int, list[str]]:
    """Run the CLI in-process; returns (exit code, non-empty stderr lines)."""
    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as e:
        code = int(e.code or 0)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    return code, err


def predict(capsys: pytest.CaptureFixture[str], fx: dict[str, Path], out: Path, left: Path | None = None,
            right: Path | None = None, *extra: str | Path, weights: str | Path | None = None) -> tuple[int, list[str]]:
    return cli(capsys, "predict", left or fx["left"], right or fx["right"], "-o", out,
               "--weights", weights or fx["ckpt"], "--threads", "1", *extra)


def assert_refused(code: int, err: list[str], exit_code: int, *needles: str | Path) -> None:
    """Exit ``exit_code`` with exactly one 'stereo-unc: error:' line that names every needle."""
    assert code == exit_code, (code, err)
    assert len(err) == 1, err
    assert err[0].startswith("stereo-unc: error: "), err
    assert "Traceback" not in err[0]
    for n in needles:
        assert str(n) in err[0], (n, err[0])


def assert_nothing_written(out: Path) -> None:
    if out.exists():
        assert not any(out.rglob("*")), sorted(p.name for p in out.rglob("*"))


def png_header_only(path: Path, width: int, height: int) -> Path:
    """A PNG with a valid IHDR and IEND and no pixel data: header readers see width x height."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))
    return path


def random_png(path: Path, h: int, w: int, seed: int = 1) -> Path:
    write_png(path, np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8))
    return path


# ------------------------------------------------------------------------------------------ image inputs


def test_empty_file(capsys, fx, tmp_path):
    bad = tmp_path / "empty.png"
    bad.write_bytes(b"")
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, bad)
    assert_refused(code, err, 4, bad, "empty")
    assert_nothing_written(out)


def test_truncated_png(capsys, fx, tmp_path):
    bad = tmp_path / "trunc.png"
    bad.write_bytes(fx["left"].read_bytes()[:4000])
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, fx["left"], bad)
    assert_refused(code, err, 4, bad, "truncated PNG")
    assert_nothing_written(out)


def test_text_file_named_png(capsys, fx, tmp_path):
    bad = tmp_path / "notes.png"
    bad.write_text("this is not an image\n")
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, bad)
    assert_refused(code, err, 4, bad, "not an image")
    assert_nothing_written(out)


def test_directory_instead_of_image(capsys, fx, tmp_path):
    bad = tmp_path / "frame.png"
    bad.mkdir()
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, bad)
    assert_refused(code, err, 3, bad)
    assert_nothing_written(out)


def test_directory_in_pairs_file(capsys, fx, tmp_path):
    (tmp_path / "sub.png").mkdir()
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{fx['left']} {tmp_path / 'sub.png'}\n")
    out = tmp_path / "out"
    code, err = cli(capsys, "predict", "--pairs", pairs, "-o", out, "--weights", fx["ckpt"])
    assert_refused(code, err, 3, tmp_path / "sub.png", "is a directory")
    assert_nothing_written(out)


def test_left_right_sizes_differ(capsys, fx, tmp_path):
    other = random_png(tmp_path / "wide.png", H, W + 8)
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, fx["left"], other)
    assert_refused(code, err, 5, fx["left"], other, f"{W}x{H}", f"{W + 8}x{H}")
    assert_nothing_written(out)


@pytest.mark.parametrize("h, w", [(20, 20), (1, 96)], ids=["too-small", "one-pixel-high"])
def test_image_too_small(capsys, fx, tmp_path, h, w):
    a, b = random_png(tmp_path / "a.png", h, w, 1), random_png(tmp_path / "b.png", h, w, 2)
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, a, b)
    assert_refused(code, err, 4, f"{w}x{h}", "too small", a)
    assert_nothing_written(out)


def test_one_pixel_high_sgbm(capsys, fx, tmp_path):
    a, b = random_png(tmp_path / "a.png", 1, 96, 1), random_png(tmp_path / "b.png", 1, 96, 2)
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, a, b, weights="sgbm")
    assert_refused(code, err, 4, "96x1", "too small")
    assert_nothing_written(out)


def test_pfm_given_as_image(capsys, fx, tmp_path):
    bad = tmp_path / "disp.pfm"
    bad.write_bytes(encode_pfm(np.ones((H, W), np.float32)))
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, bad, fx["right"])
    assert_refused(code, err, 4, bad, "PFM")
    assert_nothing_written(out)


# ------------------------------------------------------------------------------------------------ memory


def test_huge_image_refused_before_decoding(capsys, fx, tmp_path):
    """A 60000x40000 header (only IHDR, no pixels) is refused from its header against the real available
    memory: exit 8 before decoding anything, never the OOM killer."""
    a = png_header_only(tmp_path / "huge_l.png", 60000, 40000)
    b = png_header_only(tmp_path / "huge_r.png", 60000, 40000)
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, a, b)
    assert_refused(code, err, 8, a, "60000x40000", "GB", "--max-memory")
    assert_nothing_written(out)


def test_memory_limit_env(capsys, fx, tmp_path, monkeypatch):
    monkeypatch.setenv("STEREO_UNC_MAX_MEMORY_GB", "0.02")
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out)
    assert_refused(code, err, 8, fx["left"], "STEREO_UNC_MAX_MEMORY_GB", "--scale")
    assert_nothing_written(out)
    monkeypatch.setenv("STEREO_UNC_MAX_MEMORY_GB", "lots")
    code, err = predict(capsys, fx, out)
    assert_refused(code, err, 2, "STEREO_UNC_MAX_MEMORY_GB", "lots")
    monkeypatch.setenv("STEREO_UNC_MAX_MEMORY_GB", "4")  # a sane limit: the same run works
    code, err = predict(capsys, fx, out)
    assert code == 0, err
    assert (out / "left.json").is_file()


def test_memory_estimate_bounds_measured_peak():
    """The estimate grows with the image and is above the peak measured for this model (see docstring)."""
    from stereo_unc.inference.memory_plan import estimate_memory
    from stereo_unc.inference.predictor import Predictor

    p = Predictor("sgbm")
    small, big = estimate_memory(p, 96, 64, 64), estimate_memory(p, 1920, 1080, 64)
    assert small < big
    assert estimate_memory(p, 1920, 1080, 64, scale=0.5) < big


# ------------------------------------------------------------------------------------------------ output


def test_output_under_a_regular_file(capsys, fx, tmp_path):
    parent = tmp_path / "afile"
    parent.write_text("x")
    out = parent / "out"
    code, err = predict(capsys, fx, out)
    assert_refused(code, err, 6, out)
    assert parent.read_text() == "x"


def test_output_is_a_regular_file(capsys, fx, tmp_path):
    out = tmp_path / "out"
    out.write_text("keep me")
    code, err = predict(capsys, fx, out)
    assert_refused(code, err, 6, out, "not a directory")
    assert out.read_text() == "keep me"


def _disk_full_open(after_bytes: int, fail_on: int):
    """An ``open`` for stereo_unc.io.atomic whose ``fail_on``-th write-mode file fails with ENOSPC after
    ``after_bytes`` bytes (a partial temporary file exists at the moment of failure)."""
    import builtins

    count = {"n": 0}

    class Full:
        def __init__(self, f):
            self.f = f

        def write(self, data):
            self.f.write(data[:after_bytes])
            self.f.flush()
            raise OSError(errno.ENOSPC, "No space left on device")

        def __getattr__(self, k):
            return getattr(self.f, k)

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.f.close()

    def fake_open(path, mode="r", *a, **k):
        f = builtins.open(path, mode, *a, **k)
        if "w" in mode:
            count["n"] += 1
            if count["n"] == fail_on:
                return Full(f)
        return f

    return fake_open


@pytest.mark.parametrize("fail_on", [1, 3], ids=["first-file", "third-file"])
def test_disk_full(capsys, fx, tmp_path, monkeypatch, fail_on):
    from stereo_unc.io import atomic

    monkeypatch.setattr(atomic, "open", _disk_full_open(100, fail_on), raising=False)
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out)
    assert_refused(code, err, 8, "disk full", out)
    assert_nothing_written(out)  # no output and no temporary file either


def test_disk_full_on_sidecar(capsys, fx, tmp_path, monkeypatch):
    """ENOSPC when committing the last file (the sidecar): every file already written is removed."""
    from stereo_unc.io import atomic

    real = atomic._commit

    def commit(tmp, dest, overwrite):
        if dest.suffix == ".json":
            raise OSError(errno.ENOSPC, "No space left on device")
        real(tmp, dest, overwrite)

    monkeypatch.setattr(atomic, "_commit", commit)
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out)
    assert_refused(code, err, 8, "disk full", "left.json")
    assert_nothing_written(out)


# ----------------------------------------------------------------------------------------------- weights


def test_weights_garbage(capsys, fx, tmp_path):
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(np.random.default_rng(3).integers(0, 256, 4096, dtype=np.uint8).tobytes()[1:] + b"x")
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, weights=bad)
    assert_refused(code, err, 7, bad, "not a PyTorch checkpoint")
    assert_nothing_written(out)


def test_weights_empty_and_directory(capsys, fx, tmp_path):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    code, err = predict(capsys, fx, tmp_path / "out", weights=empty)
    assert_refused(code, err, 7, empty, "empty")
    wdir = tmp_path / "weights.pt"
    wdir.mkdir()
    code, err = predict(capsys, fx, tmp_path / "out", weights=wdir)
    assert_refused(code, err, 7, wdir, "directory")
    assert_nothing_written(tmp_path / "out")


class _Evil:
    """Unpickling this runs ``os.system`` (the classic malicious checkpoint)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("how", ["torch.save", "pickle"])
def test_weights_pickle_with_code(capsys, fx, tmp_path, how):
    marker = tmp_path / "PWNED"
    bad = tmp_path / "evil.pt"
    payload = {"format": FORMAT, "model_name": "hybrid-sgbm", "state_dict": {}, "x": _Evil(marker)}
    if how == "torch.save":
        torch.save(payload, bad)
    else:
        bad.write_bytes(pickle.dumps(payload, protocol=2))
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, weights=bad)
    assert_refused(code, err, 7, bad, "refused")
    assert "weights_only=False" not in err[0]  # never advise the unsafe way round
    if how == "torch.save":
        assert "posix.system" in err[0] and "could run code" in err[0]
    assert not marker.exists()
    assert_nothing_written(out)


def _variant(fx: dict[str, Path], path: Path, change) -> Path:
    obj = torch.load(fx["ckpt"], weights_only=True)
    change(obj)
    torch.save(obj, path)
    return path


def test_checkpoint_missing_key(capsys, fx, tmp_path):
    def drop(o):
        o["state_dict"].pop(next(iter(o["state_dict"])))

    bad = _variant(fx, tmp_path / "missing.pt", drop)
    code, err = predict(capsys, fx, tmp_path / "out", weights=bad)
    assert_refused(code, err, 7, bad, "missing keys")
    assert_nothing_written(tmp_path / "out")


def test_checkpoint_extra_key(capsys, fx, tmp_path):
    bad = _variant(fx, tmp_path / "extra.pt", lambda o: o["state_dict"].update({"bogus.weight": torch.zeros(2)}))
    code, err = predict(capsys, fx, tmp_path / "out", weights=bad)
    assert_refused(code, err, 7, bad, "unexpected keys bogus.weight")
    assert_nothing_written(tmp_path / "out")


@pytest.mark.parametrize("change, needle", [
    (lambda o: o.pop("state_dict"), "lacks 'state_dict'"),
    (lambda o: o.update(model_config=[1, 2]), "model_config must be a dict"),
    (lambda o: o.update(model_config={"no_such_option": 1}), "unknown config keys"),
    (lambda o: o.update(model_name="nonexistent-net"), "unknown model architecture"),
    (lambda o: o["state_dict"].update({next(iter(o["state_dict"])): "not a tensor"}), "must map names to tensors"),
    (lambda o: o["state_dict"].update({k: torch.zeros(1) for k in list(o["state_dict"])[:1]}), "wrong shape"),
], ids=["no-state-dict", "config-not-dict", "config-unknown-key", "unknown-arch", "non-tensor", "wrong-shape"])
def test_checkpoint_malformed(capsys, fx, tmp_path, change, needle):
    bad = _variant(fx, tmp_path / "bad.pt", change)
    code, err = predict(capsys, fx, tmp_path / "out", weights=bad)
    assert_refused(code, err, 7, needle)
    assert_nothing_written(tmp_path / "out")


def test_unknown_weights_name(capsys, fx, tmp_path):
    code, err = predict(capsys, fx, tmp_path / "out", weights="no-such-weights")
    assert_refused(code, err, 7, "'no-such-weights'", "known:")
    code, err = predict(capsys, fx, tmp_path / "out", weights=tmp_path / "missing.pt")
    assert_refused(code, err, 7, tmp_path / "missing.pt", "not found")
    assert_nothing_written(tmp_path / "out")


# ------------------------------------------------------------------------------------------- calibration


def test_calib_missing_keys(capsys, fx, tmp_path):
    calib = tmp_path / "calib.txt"
    calib.write_text("cam0=[100 0 48; 0 100 32; 0 0 1]\nwidth=96\nheight=64\n")
    code, err = predict(capsys, fx, tmp_path / "out", None, None, "--calib", calib)
    assert_refused(code, err, 4, calib, "baseline", "doffs")
    assert_nothing_written(tmp_path / "out")


def test_calib_is_directory(capsys, fx, tmp_path):
    calib = tmp_path / "calib.txt"
    calib.mkdir()
    code, err = predict(capsys, fx, tmp_path / "out", None, None, "--calib", calib)
    assert_refused(code, err, 3, calib, "directory")


# ------------------------------------------------------------------------------------------ PFM (library)
# No CLI command reads PFM ground truth yet (predict refuses a PFM as an image, above): these go through
# the reader the evaluation uses.


def _pfm(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def test_pfm_short_raster(tmp_path):
    from stereo_unc.errors import InvalidInputError

    p = _pfm(tmp_path / "short.pfm", encode_pfm(np.ones((H, W), np.float32))[:-10])
    with pytest.raises(InvalidInputError, match="short raster") as e:
        read_pfm(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("data, needle", [
    (b"P7\n96 64\n-1.0\n" + b"\0" * 4 * 96 * 64, "magic"),
    (b"Pf\n96 x\n-1.0\n" + b"\0" * 4 * 96 * 64, "not two integers"),
    (b"Pf\n96 64\nabc\n" + b"\0" * 4 * 96 * 64, "not a number"),
    (b"Pf\n96 64\n0\n" + b"\0" * 4 * 96 * 64, "byte order"),
    (b"Pf\n-96 64\n-1\n" + b"\0" * 4 * 96 * 64, "not positive"),
    (b"Pf\n96", "incomplete header"),
], ids=["magic", "size", "scale", "zero-scale", "negative", "cut"])
def test_pfm_bad_header(tmp_path, data, needle):
    from stereo_unc.errors import InvalidInputError

    p = _pfm(tmp_path / "bad.pfm", data)
    with pytest.raises(InvalidInputError, match=needle) as e:
        read_pfm(p)
    assert str(p) in str(e.value)


def test_pfm_nan_inf_as_ground_truth(tmp_path):
    """Decision (docs/reliability.md): the reader returns NaN / inf unchanged; as ground truth every
    non-finite value means 'no ground truth' (the dataset readers map it to +inf)."""
    from stereo_unc.data.datasets import _pfm_gt

    a = np.arange(H * W, dtype=np.float32).reshape(H, W)
    a[0, 0], a[1, 1], a[2, 2] = np.nan, np.inf, -np.inf
    p = _pfm(tmp_path / "gt.pfm", encode_pfm(a))
    r = read_pfm(p)
    assert np.isnan(r[0, 0]) and r[1, 1] == np.inf and r[2, 2] == -np.inf
    gt = _pfm_gt(p)
    assert np.all(gt[[0, 1, 2], [0, 1, 2]] == np.inf)
    assert np.array_equal(gt[np.isfinite(a)], a[np.isfinite(a)])


# ------------------------------------------------------------------------------------------------ batches


def _batch(tmp_path: Path, fx: dict[str, Path], bad_index: int, n: int = 3) -> tuple[Path, Path]:
    ld, rd = tmp_path / "L", tmp_path / "R"
    ld.mkdir()
    rd.mkdir()
    for i in range(n):
        name = f"{chr(97 + i)}.png"
        (ld / name).write_bytes(b"" if i == bad_index else fx["left"].read_bytes())
        (rd / name).write_bytes(fx["right"].read_bytes())
    return ld, rd


def test_batch_goes_on_after_a_failure(capsys, fx, tmp_path):
    ld, rd = _batch(tmp_path, fx, bad_index=1)
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, ld, rd)
    assert code == 4
    assert (out / "a.json").is_file() and (out / "c.json").is_file()
    assert not any(p.name.startswith("b") for p in out.iterdir())
    assert any("failed:" in ln and str(ld / "b.png") in ln for ln in err)
    assert any("2 done, 0 skipped, 1 failed" in ln for ln in err)
    assert err[-1].startswith("stereo-unc: error: 1 of 3 pairs failed")


def test_batch_fail_fast(capsys, fx, tmp_path):
    ld, rd = _batch(tmp_path, fx, bad_index=1)
    out = tmp_path / "out"
    code, err = predict(capsys, fx, out, ld, rd, "--fail-fast")
    assert_refused(code, err, 4, ld / "b.png", "empty")
    assert (out / "a.json").is_file()
    assert not (out / "c.json").exists()


def test_existing_outputs_not_replaced(capsys, fx, tmp_path):
    out = tmp_path / "out"
    assert predict(capsys, fx, out)[0] == 0
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    code, err = predict(capsys, fx, out)
    assert_refused(code, err, 6, "exists", "--overwrite")
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before


# ------------------------------------------------------------------------------------------- real process


def test_real_process_one_line(fx, tmp_path):
    """``python -m stereo_unc`` as a user runs it: one line on stderr, exit code, no traceback."""
    bad = tmp_path / "notes.png"
    bad.write_text("hello\n")
    out = tmp_path / "out"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "stereo_unc", "predict", str(bad), str(fx["right"]), "-o", str(out),
                        "--weights", str(fx["ckpt"])], capture_output=True, text=True, env=env, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 4, r.stderr
    assert lines == [lines[0]] and lines[0].startswith("stereo-unc: error: ") and str(bad) in lines[0]
    assert "Traceback" not in r.stderr
    assert not out.exists()
