"""STTR building blocks, batching, and the strict checkpoint loader (tiny configs; fast)."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from stereo_unc.errors import InputNotFoundError, InvalidInputError, SizeMismatchError, WeightsError
from stereo_unc.models.sttr import STTR_CONFIGS, build_sttr, load_sttr_checkpoint, normalize
from stereo_unc.models.sttr.attention import MultiheadAttentionRelative, attention_reference
from stereo_unc.models.sttr.backbone import PairBatchNorm2d
from stereo_unc.models.sttr.pos_encoding import relative_sine_encoding

TINY = STTR_CONFIGS["sttr-tiny"]
FIX = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "sttr_parity"


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _tiny(seed: int = 0, mog_k: int | None = None, cfg=TINY):
    torch.manual_seed(seed)
    return build_sttr(cfg, mog_k).eval()


@pytest.mark.parametrize("cross,causal,chunk,w", [(False, False, 1, 13), (True, False, 10**9, 13), (True, True, 1, 13),
                                                 (False, False, 10**9, 70), (True, True, 10**5, 75),
                                                 (True, False, 1, 97)])
def test_fast_attention_matches_reference(cross: bool, causal: bool, chunk: int, w: int) -> None:
    """Chunked, blocked attention == the official term-by-term computation (one block at W = 13; several,
    with and without padding, at W = 70, 75, 97; one row per chunk and several)."""
    torch.manual_seed(1)
    mha = MultiheadAttentionRelative(32, 4).double()
    mha.chunk_bytes = chunk  # 1 byte -> one row per chunk
    with torch.no_grad():
        mha.in_proj_bias.normal_()
    q = torch.randn(5, w, 32, dtype=torch.float64)
    k = torch.randn(5, w, 32, dtype=torch.float64) if cross else None
    pos = relative_sine_encoding(w, 3 * w, 32).double()
    with torch.no_grad():
        out, raw = mha(q, k, pos, causal=causal, need_raw=True)
        ref_out, ref_raw = attention_reference(mha, q, k, pos, causal=causal)
    torch.testing.assert_close(out, ref_out, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(raw, ref_raw, rtol=1e-10, atol=1e-10)
    with torch.no_grad():  # the fused path (no raw requested) agrees too
        out2, raw2 = mha(q, k, pos, causal=causal)
    assert raw2 is None
    torch.testing.assert_close(out2, ref_out, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("cross,causal,chunk", [(False, False, 1), (True, True, 1), (True, False, 10**9),
                                               (True, True, 3 * 10**5)])
def test_fast_attention_worker_threads_match_reference(cross: bool, causal: bool, chunk: int) -> None:
    """With 2 threads at inference the row chunks go to single-threaded workers: same results (raw rows are
    accumulated by one worker each), and the thread count is restored afterwards."""
    torch.manual_seed(3)
    mha = MultiheadAttentionRelative(32, 4).double()
    mha.chunk_bytes = chunk
    w = 45
    q = torch.randn(7, w, 32, dtype=torch.float64)
    k = torch.randn(7, w, 32, dtype=torch.float64) if cross else None
    pos = relative_sine_encoding(w, 3 * w, 32).double()
    torch.set_num_threads(2)
    with torch.no_grad():
        out, raw = mha(q, k, pos, causal=causal, need_raw=True)
        out2, _ = mha(q, k, pos, causal=causal)
    assert torch.get_num_threads() == 2
    torch.set_num_threads(1)
    with torch.no_grad():
        ref_out, ref_raw = attention_reference(mha, q, k, pos, causal=causal)
    torch.testing.assert_close(out, ref_out, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(raw, ref_raw, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out2, ref_out, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("causal", [False, True])
def test_fast_attention_gradients_match_reference(causal: bool) -> None:
    """The autograd path (no reused buffers, no in-place ops) gives the reference's gradients."""
    torch.manual_seed(2)
    mha = MultiheadAttentionRelative(16, 2).double()
    mha.chunk_bytes = 1
    w = 41  # two blocks, padded
    q = torch.randn(3, w, 16, dtype=torch.float64, requires_grad=True)
    k = torch.randn(3, w, 16, dtype=torch.float64, requires_grad=True)
    pos = relative_sine_encoding(w, 3 * w, 16).double()
    out, raw = mha(q, k, pos, causal=causal, need_raw=True)
    ref_out, ref_raw = attention_reference(mha, q, k, pos, causal=causal)
    gy, gr = torch.randn_like(out), torch.randn_like(raw)
    fin = torch.isfinite(ref_raw)
    grads = torch.autograd.grad((out * gy).sum() + (raw[fin] * gr[fin]).sum(), (q, k, mha.in_proj_weight))
    ref = torch.autograd.grad((ref_out * gy).sum() + (ref_raw[fin] * gr[fin]).sum(), (q, k, mha.in_proj_weight))
    for g, gref in zip(grads, ref, strict=True):
        torch.testing.assert_close(g, gref, rtol=1e-9, atol=1e-9)


def test_pair_batchnorm() -> None:
    torch.manual_seed(0)
    bn = PairBatchNorm2d(3)
    with torch.no_grad():
        bn.weight.uniform_(0.5, 2)
        bn.bias.normal_()
    x = torch.randn(2, 3, 5, 7)
    ref = F.batch_norm(x, None, None, bn.weight, bn.bias, True, 0.1, 1e-5)
    assert torch.equal(bn(x), ref)  # N = 1: exactly the official BatchNorm (track_running_stats=False)
    xs = torch.randn(6, 3, 5, 7) * torch.arange(1, 7.0).view(6, 1, 1, 1)  # 3 pairs, different statistics
    y = bn(xs)
    for i in range(3):
        alone = bn(xs[[i, 3 + i]])
        torch.testing.assert_close(y[[i, 3 + i]], alone, rtol=0, atol=1e-6)
    y2 = bn(xs.to(memory_format=torch.channels_last))  # the non-contiguous path
    torch.testing.assert_close(y2, y, rtol=0, atol=1e-6)


def test_batch_equals_pairs_alone() -> None:
    model = _tiny().double()
    torch.manual_seed(3)
    left = torch.randn(3, 3, 128, 160, dtype=torch.float64)
    right = torch.roll(left, -4, dims=3) + 0.1 * torch.randn_like(left)
    left[1] *= 3.0  # pairs with very different statistics
    right[1] *= 3.0
    with torch.no_grad():
        batch = model(left, right)
        for i in range(3):
            alone = model(left[i:i + 1], right[i:i + 1])
            for key in ("disp", "occ", "disp_low_res", "attn_ot_log"):
                torch.testing.assert_close(batch[key][i:i + 1], alone[key], rtol=1e-9, atol=1e-8)


def test_outputs_and_downsample_override() -> None:
    model = _tiny()
    left, right = torch.randn(1, 3, 128, 144), torch.randn(1, 3, 128, 144)
    with torch.no_grad():
        for s, (hh, ww) in [(None, (32, 36)), (3, (43, 48)), (5, (26, 29))]:
            out = model(left, right, downsample=s)
            assert out["disp"].shape == (1, 128, 144) and out["occ"].shape == (1, 128, 144)
            assert out["disp_low_res"].shape == (1, hh, ww)
            assert out["attn_ot_log"].shape == (1, hh, ww + 1, ww + 1)
            assert torch.isfinite(out["disp"]).all() and ((out["occ"] >= 0) & (out["occ"] <= 1)).all()
            assert "mog_raw" not in out and "attn_ot" not in out
    model.train()
    out = model(left, right)
    assert "attn_ot" in out
    # official marginals: each non-dustbin row of the plan sums to 1 after the 2W rescaling
    rows = out["attn_ot"][..., :-1, :].sum(-1)
    torch.testing.assert_close(rows, torch.ones_like(rows), atol=1e-4, rtol=0)


def test_input_errors() -> None:
    model = _tiny()
    with pytest.raises(SizeMismatchError, match="differ"):
        model(torch.zeros(1, 3, 128, 128), torch.zeros(1, 3, 128, 136))
    with pytest.raises(InvalidInputError, match="too small"):
        model(torch.zeros(1, 3, 96, 256), torch.zeros(1, 3, 96, 256))
    with pytest.raises(InvalidInputError, match="\\[N, 3, H, W\\]"):
        model(torch.zeros(3, 128, 128), torch.zeros(3, 128, 128))
    with pytest.raises(InvalidInputError, match="uint8"):
        normalize(torch.zeros(3, 4, 4))


def test_normalize_values() -> None:
    img = torch.tensor([0, 128, 255], dtype=torch.uint8).view(3, 1, 1).expand(3, 2, 2)
    out = normalize(img)
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    expect = torch.tensor([(v / 255.0 - m) / s for v, m, s in zip((0, 128, 255), mean, std, strict=True)])
    torch.testing.assert_close(out[:, 0, 0], expect.float())
    assert out.dtype == torch.float32 and normalize(img[None]).shape == (1, 3, 2, 2)


def _official_layout(model) -> dict[str, torch.Tensor]:
    """A released-format state_dict: module. prefix and legacy BN running statistics."""
    sd = {}
    for name, t in model.state_dict().items():
        sd["module." + name] = t.clone()
    for name, m in model.named_modules():
        if isinstance(m, PairBatchNorm2d):
            sd[f"module.{name}.running_mean"] = torch.zeros(m.num_features)
            sd[f"module.{name}.running_var"] = torch.ones(m.num_features)
            sd[f"module.{name}.num_batches_tracked"] = torch.tensor(7)
    return sd


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    model = _tiny(5)
    path = tmp_path / "ck.pth.tar"
    torch.save({"epoch": 3, "state_dict": _official_layout(model), "optimizer": {}, "best_pred": 1.5}, path)
    loaded, info = load_sttr_checkpoint(path)
    assert info["config"] == "sttr-tiny" and info["mog_k"] is None and not info["has_uncertainty"]
    assert info["had_module_prefix"] and info["epoch"] == 3 and info["best_pred"] == 1.5
    n_bn = sum(isinstance(m, PairBatchNorm2d) for m in model.modules())
    assert info["dropped_bn_buffers"] == 3 * n_bn
    x = torch.randn(1, 3, 128, 128)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, x.flip(3))["disp"], model(x, x.flip(3))["disp"], rtol=0, atol=0)


def test_checkpoint_strict_errors(tmp_path: Path) -> None:
    sd = _official_layout(_tiny())
    missing = dict(sd)
    del missing["module.transformer.cross_attn_layers.0.norm2.weight"]
    with pytest.raises(WeightsError, match="missing keys: transformer.cross_attn_layers.0.norm2.weight"):
        load_sttr_checkpoint({"state_dict": missing}, cfg=TINY)
    extra = dict(sd, **{"module.transformer.extra_thing": torch.zeros(2)})
    with pytest.raises(WeightsError, match="unexpected keys: transformer.extra_thing"):
        load_sttr_checkpoint({"state_dict": extra}, cfg=TINY)
    # a running_mean that does not belong to a batch-norm layer is not silently dropped
    stray = dict(sd, **{"module.regression_head.cal.in_conv.running_mean": torch.zeros(16)})
    with pytest.raises(WeightsError, match="regression_head.cal.in_conv.running_mean"):
        load_sttr_checkpoint({"state_dict": stray}, cfg=TINY)
    shape = dict(sd, **{"module.regression_head.cal.in_conv.bias": torch.zeros(5)})
    with pytest.raises(WeightsError, match="shape mismatches: regression_head.cal.in_conv.bias"):
        load_sttr_checkpoint(shape, cfg=TINY)
    with pytest.raises(WeightsError, match="closest"):  # no preset matches
        load_sttr_checkpoint(missing)
    with pytest.raises(WeightsError, match="not tensors"):
        load_sttr_checkpoint({"state_dict": {"a": 1}})


class _Custom:  # a pickled class: needs more than weights_only
    pass


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_checkpoint_unsafe_corrupt_missing(tmp_path: Path) -> None:
    unsafe = tmp_path / "unsafe.pth"
    torch.save({"state_dict": {}, "args": _Custom()}, unsafe)
    with pytest.raises(WeightsError, match="weights_only"):
        load_sttr_checkpoint(unsafe)
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(WeightsError, match="not a readable"):
        load_sttr_checkpoint(bad)
    with pytest.raises(InputNotFoundError):
        load_sttr_checkpoint(tmp_path / "nope.pth")
    raw = tmp_path / "raw.pkl"
    raw.write_bytes(pickle.dumps({"x": _Custom()}))
    with pytest.raises(WeightsError):
        load_sttr_checkpoint(raw)


def test_checkpoint_parametrized_weight_norm_names() -> None:
    model = _tiny(2)
    sd = {}
    for k, v in model.state_dict().items():
        k = k.replace("weight_g", "parametrizations.weight.original0")
        k = k.replace("weight_v", "parametrizations.weight.original1")
        sd[k] = v
    loaded, info = load_sttr_checkpoint(sd)
    assert info["renamed_weight_norm"] > 0
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)


def test_checkpoint_with_mog_heads() -> None:
    model = _tiny(4, mog_k=3)
    loaded, info = load_sttr_checkpoint(model.state_dict())
    assert info["mog_k"] == 3 and info["has_uncertainty"] and loaded.mog_k == 3


def test_fixture_checkpoint_missing_key_named() -> None:
    if not (FIX / "checkpoint.pth.tar").is_file():
        pytest.skip(f"fixture checkpoint not available at {FIX}")
    ck = torch.load(FIX / "checkpoint.pth.tar", map_location="cpu", weights_only=True)
    del ck["state_dict"]["regression_head.phi"]
    with pytest.raises(WeightsError, match="regression_head.phi"):
        load_sttr_checkpoint(ck)
