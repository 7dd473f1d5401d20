"""stereo_unc.profiling and `stereo-unc profile`: FLOPs against hand counts, the architecture count against the
official STTR computation and the executed count, stable JSON, tiny runs."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from stereo_unc import profiling as P
from stereo_unc.cli.common import dumps
from stereo_unc.errors import OptionError

torch.set_num_threads(1)

TOP_KEYS = {"schema", "model", "input", "device", "flops", "stages", "latency", "memory", "throughput"}
STAGE_KEYS = {"name", "module", "flops", "gflops", "executed_flops", "executed_gflops", "flops_percent", "params",
              "median_s", "p90_s", "note"}
LATENCY_KEYS = {"warmup", "repeats", "end_to_end", "network", "samples_s", "scope", "runtime"}
FLOPS_KEYS = {"architecture", "executed", "differ", "counted", "not_counted"}
MODEL_KEYS = {"name", "family", "K", "params", "params_m", "config", "file_size_bytes", "file_size_note",
              "sha256", "untrained", "weights"}
PAPER = Path(__file__).resolve().parents[2] / "shared" / "paper" / "mog-el-stereo.tex"
#: the official STTR at 384x1248, attention stride 3, as the official code counts it (issue 38)
OFFICIAL_STTR_FLOPS = 1.77e12


def test_conv_flops_equal_hand_count() -> None:
    conv = nn.Conv2d(3, 8, 3, padding=1)
    strided = nn.Conv2d(8, 5, 3, stride=2, padding=1, bias=False)
    x = torch.randn(2, 3, 10, 12)
    total, _, by_op = P.count_flops(lambda: strided(conv(x)))
    first = 2 * (2 * 10 * 12 * 8) * (3 * 3 * 3)  # 2 FLOPs per multiply-add, per output element
    second = 2 * (2 * 5 * 6 * 5) * (8 * 3 * 3)
    assert total == first + second
    assert by_op == {"convolution": first + second}


def test_linear_and_transposed_conv_flops() -> None:
    lin = nn.Linear(7, 4)
    up = nn.ConvTranspose2d(6, 2, 3, stride=2)
    total, _, _ = P.count_flops(lambda: lin(torch.randn(5, 7)))
    assert total == 2 * 5 * 7 * 4
    x = torch.randn(1, 6, 4, 5)
    total, _, _ = P.count_flops(lambda: up(x))
    assert total == 2 * (1 * 4 * 5) * 6 * 2 * 9  # each input pixel scatters a 3x3 kernel per output channel


@pytest.mark.parametrize("with_pos", [False, True])
def test_sttr_attention_flops_equal_hand_count(with_pos: bool) -> None:
    from stereo_unc.models.sttr.attention import MultiheadAttentionRelative

    r, w, c, e = 3, 10, 16, 4
    mha = MultiheadAttentionRelative(c, e)
    x = torch.randn(r, w, c)
    pos = torch.randn(2 * w - 1, c) if with_pos else None
    total, _, _ = P.count_flops(lambda: mha(x, None, pos))
    expected = 2 * r * w * c * 3 * c  # q, k, v projections
    expected += 2 * 2 * r * w * w * c  # q k^T and softmax(.) v over all heads (fused CPU attention)
    expected += 2 * r * w * c * c  # output projection
    if with_pos:
        expected += 2 * (2 * w - 1) * c * 2 * c  # projections of the 2W-1 relative encodings
        expected += 2 * 2 * r * w * (2 * w - 1) * c  # q . k_r and k . q_r against every distance
    assert total == expected


def test_cpu_fused_attention_is_counted_like_meta() -> None:
    q = torch.randn(2, 3, 9, 8)
    cpu, _, _ = P.count_flops(lambda: F.scaled_dot_product_attention(q, q, q))
    m = q.to("meta")
    meta, _, _ = P.count_flops(lambda: F.scaled_dot_product_attention(m, m, m))
    assert cpu == meta == 2 * 2 * (2 * 3) * 9 * 9 * 8


@pytest.mark.parametrize(("causal", "cross"), [(False, False), (True, True)])
def test_official_attention_call_count_is_the_reference_computation(causal: bool, cross: bool) -> None:
    """The architecture's count of one attention call is what FlopCounterMode counts on the official computation
    (``attention_reference``: the gathered [W, W, C] encoding table and all four W x W products)."""
    from stereo_unc.models.sttr.attention import MultiheadAttentionRelative, attention_reference

    r, w, c, e = 3, 10, 16, 4
    mha = MultiheadAttentionRelative(c, e).to("meta")
    x = torch.empty(r, w, c, device="meta")
    key = torch.empty(r, w, c, device="meta") if cross else None
    pos = torch.empty(2 * w - 1, c, device="meta")
    total, _, _ = P.count_flops(lambda: attention_reference(mha, x, key, pos, causal))
    assert total == P.sttr_attention_call_flops(r, w, c)
    executed, _, _ = P.count_flops(lambda: mha(x, key, pos, causal))
    assert executed < total  # this implementation projects the 2W - 1 encodings only


def test_official_sttr_architecture_count_at_384x1248_stride_3() -> None:
    from stereo_unc.models.sttr import STTR_CONFIGS

    cfg = STTR_CONFIGS["sttr"]
    stages = P.sttr_architecture_flops(cfg, 384, 1248, 3)
    total = sum(stages.values())
    assert abs(total - OFFICIAL_STTR_FLOPS) <= 0.05 * OFFICIAL_STTR_FLOPS, total
    # the transformer by hand: 128 token rows of 416 tokens, 6 layers of 3 attention calls (self on both views)
    c, w, rows = 128, 416, 128
    calls = [2 * rows, rows, rows]
    per_layer = sum(8 * r * w * c * c + 4 * w * w * c * c + 8 * r * w * w * c for r in calls)
    assert stages["transformer"] == 6 * per_layer
    # the full-resolution tokenizer convs: [128 upsampled + 3 image] -> 128 -> 128, 3x3, on both views
    assert stages["tokenizer"] > 2 * 2 * 384 * 1248 * 9 * (131 * 128 + 128 * 128)


@pytest.mark.parametrize(("name", "changes", "size", "stride"), [
    ("sttr", {"channel_dim": 32, "nheads": 4, "num_attn_layers": 1, "cal_num_blocks": 2}, (130, 150), 3),
    ("sttr-light", {}, (128, 160), 2),
    ("sttr-tiny", {}, (137, 203), 4),
])
def test_sttr_architecture_count_of_the_convolutions_is_the_executed_count(
        name: str, changes: dict, size: tuple[int, int], stride: int) -> None:
    """Backbone, tokenizer and CAL: the count from the layer shapes equals the count of a forward pass; the
    transformer's is larger (the official per-call encoding table and the last layer's left-view update)."""
    from stereo_unc.models.sttr import STTR_CONFIGS, build_sttr

    cfg = STTR_CONFIGS[name].with_(**changes)
    model = build_sttr(cfg).to("meta").eval()
    model.set_chunk_bytes(2**62)
    x = torch.empty(1, 3, *size, device="meta")
    total, by_module, _ = P.count_flops(lambda: model(x, x, downsample=stride))
    stages = [s for s in P.STAGES["sttr"] if s[1] != "mog_head"]
    executed = P.exclusive({k: float(v) for k, v in by_module.items()}, stages, float(total))
    arch = P.sttr_architecture_flops(cfg, *size, stride)
    for path in ("backbone", "tokenizer", "pos_encoder", "regression_head", "regression_head.cal"):
        assert arch[path] == executed[path], path
    assert arch["transformer"] > executed["transformer"]
    assert executed[""] == 0


def test_module_attribution_and_exclusive_stages() -> None:
    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.a = nn.Linear(4, 4)
            self.b = nn.Sequential(nn.Linear(4, 3), nn.Linear(3, 2))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.b(self.a(x)) @ torch.ones(2, 6)  # the matmul lies in no stage module

    net = Net()
    total, by_module, _ = P.count_flops(lambda: net(torch.randn(1, 4)))
    stages = [("a", "a"), ("b", "b"), ("b1", "b.1")]
    excl = P.exclusive({k: float(v) for k, v in by_module.items()}, stages, float(total))
    assert excl == {"a": 32.0, "b": 24.0, "b.1": 12.0, "": 24.0}
    params = P.count_params(net, stages)
    assert params == {"a": 20, "b": 15, "b.1": 8, "": 0}
    assert sum(params.values()) == sum(p.numel() for p in net.parameters())


def _check_schema(rec: dict) -> None:
    assert set(rec) == TOP_KEYS
    assert rec["schema"] == P.SCHEMA
    assert MODEL_KEYS <= set(rec["model"])
    assert set(rec["flops"]) == FLOPS_KEYS
    assert set(rec["latency"]) == LATENCY_KEYS
    for s in rec["stages"]:
        assert set(s) == STAGE_KEYS
    arch = [s["flops"] for s in rec["stages"] if s["flops"] is not None]
    executed = [s["executed_flops"] for s in rec["stages"] if s["executed_flops"] is not None]
    assert sum(arch) == rec["flops"]["architecture"]["total"]
    assert sum(executed) == rec["flops"]["executed"]["total"]
    assert rec["flops"]["differ"] == (sum(arch) != sum(executed))
    assert sum(s["params"] for s in rec["stages"]) == rec["model"]["params"]
    json.loads(dumps(rec))  # JSON-ready


def test_profile_tiny_hybrid_schema_and_heads() -> None:
    rec = P.profile_model(arch="hybrid-sgbm", size=(64, 96), repeats=2, warmup=1, threads=1)
    _check_schema(rec)
    names = [s["name"] for s in rec["stages"]]
    assert names == ["sgbm", P.RESIDUAL_STAGE["hybrid"], "refine U-Net", "MoG heads", "MoG-EL moments"]
    heads = next(s for s in rec["stages"] if s["name"] == "MoG heads")
    from stereo_unc.models.hybrid import HybridConfig, HybridStereo

    head = HybridStereo(HybridConfig(K=20)).refine.mog_head
    convs = [m for m in head.modules() if isinstance(m, nn.Conv2d)]
    assert convs[-1].out_channels == 4 * 20 and all(c.stride == (1, 1) for c in convs)
    assert heads["params"] == sum(p.numel() for p in head.parameters())
    assert not rec["flops"]["differ"] and rec["flops"]["architecture"]["basis"] == P.ARCHITECTURE_BASIS["hybrid"]
    # every conv of the head runs at 1/2 resolution (32x48), 'same' padding: 2 FLOPs per multiply-add
    assert heads["flops"] == heads["executed_flops"] == sum(
        2 * 32 * 48 * c.out_channels * c.in_channels * c.kernel_size[0] * c.kernel_size[1] for c in convs)
    assert rec["latency"]["end_to_end"]["median_s"] > 0
    assert len(rec["latency"]["samples_s"]) == 2
    assert rec["memory"]["peak_mib"] >= rec["memory"]["baseline_mib"] > 0
    assert rec["input"]["max_disp"] == 48


def test_profile_tiny_sttr_meta_count_equals_cpu_count() -> None:
    meta = P.profile_model(arch="sttr-tiny", heads=2, size=(128, 192), repeats=1, warmup=0, threads=1)
    _check_schema(meta)
    assert meta["flops"]["executed"]["counted_on"] == "meta"
    assert [s["name"] for s in meta["stages"]] == [
        "backbone", "tokenizer", "position encoding", "transformer", "regression/OT", "CAL", "MoG heads",
        P.RESIDUAL_STAGE["sttr"], "MoG-EL moments"]
    cpu = P.profile_model(arch="sttr-tiny", heads=2, size=(128, 192), repeats=0, threads=1,
                          flops_device="device")
    assert cpu["flops"]["executed"]["counted_on"] == "cpu"
    assert cpu["flops"]["executed"]["total"] == meta["flops"]["executed"]["total"]
    assert [s["executed_flops"] for s in cpu["stages"]] == [s["executed_flops"] for s in meta["stages"]]
    assert cpu["flops"]["architecture"] == meta["flops"]["architecture"]
    assert cpu["latency"]["end_to_end"]["median_s"] is None and cpu["memory"] is None


def test_compare_mog_tiny_overheads() -> None:
    res = P.compare_mog(arch="sttr-tiny", ks=(3,), size=(128, 192), repeats=0, threads=1)
    assert res["schema"] == P.COMPARE_SCHEMA
    assert [v["variant"] for v in res["variants"]] == ["no heads", "K=3"]
    assert "MoG heads" not in [s["name"] for s in res["variants"][0]["stages"]]
    base, with_heads = res["variants"]
    # heads on 2C = 64 channels: WN-conv 64->128, 128->64 (weight_g per output), 4 WN-convs 64->K, conv 64->1
    for row, k in zip(res["overhead"], (3,), strict=True):
        wn = (64 * 128 * 9 + 128 + 128) + (128 * 64 * 9 + 64 + 64) + 4 * (64 * k * 9 + k + k)
        assert round(row["params_m"] * 1e6) == wn + 64 * 9 + 1
        # the heads' 3x3 convs run on the 32 x 48 token grid (stride 4 at 128x192): the architecture's overhead
        heads = 2 * 32 * 48 * 9 * (64 * 128 + 128 * 64 + 4 * 64 * k + 64 * 1)
        assert round(row["gflops"] * 1e9) == heads
        assert row["percent"] == pytest.approx(100 * heads / base["flops"]["architecture"]["total"])
        # this implementation also runs the last layer's left-view update for the heads' features
        assert row["executed_gflops"] > row["gflops"]
        assert row["heads_seconds"] is None  # not timed with repeats=0
    assert with_heads["flops"]["architecture"]["total"] - base["flops"]["architecture"]["total"] == heads
    json.loads(dumps(res))


def test_default_stages_name_the_ensemble_and_the_cue_head() -> None:
    """Every conv of the default is in a named stage (the residual stage, soft census and glue, has no
    convolutions), and the refinement ensemble and the cue head are timed by their hooks."""
    from stereo_unc.weights import load_weights

    rec = P.profile_model("default", size=(64, 96), repeats=1, warmup=0, threads=1)
    _check_schema(rec)
    st = {s["name"]: s for s in rec["stages"]}
    m = load_weights("default").model
    assert st["refinement ensemble"]["params"] == sum(p.numel() for p in m.members.parameters())
    assert st["cue head"]["params"] == sum(p.numel() for p in m.cue.parameters())
    assert st["refinement ensemble"]["flops"] == 2 * st["refine U-Net"]["flops"]  # two copies of the refinement
    assert st["cue head"]["flops"] > 0 and st[P.RESIDUAL_STAGE["hybrid"]]["flops"] == 0
    assert st["refinement ensemble"]["median_s"] > 0 and st["cue head"]["median_s"] > 0


def test_compare_mog_of_the_default_strips_every_uncertainty_part() -> None:
    """The default (a cue-head hybrid with a refinement ensemble): the baseline without heads keeps only the
    refinement, and the parameters it drops are exactly the uncertainty U-Net's, the cue head's and the
    members'."""
    from stereo_unc.weights import load_weights

    res = P.compare_mog("default", ks=(20,), size=(64, 96), repeats=0, threads=1)
    assert [v["variant"] for v in res["variants"]] == ["no heads", "K=20"]
    m = load_weights("default").model
    dropped = sum(p.numel() for part in (m.unc, m.cue, m.members) for p in part.parameters())
    assert round(res["overhead"][0]["params_m"] * 1e6) == dropped
    assert res["variants"][0]["flops"]["architecture"]["total"] < res["variants"][1]["flops"]["architecture"]["total"]


def test_paper_overhead_is_the_papers_table() -> None:
    p = P.PAPER_OVERHEAD
    assert round(100 * p["gflops"] / p["baseline_gflops"], 2) == p["percent"]
    if not PAPER.is_file():
        pytest.skip(f"the paper is not at {PAPER}")
    text = PAPER.read_text()
    table = text[text.index(r"\label{table: flops}") - 600:text.index(r"\label{table: flops}")]
    nums = [[float(x) for x in re.findall(r"\d+\.\d+", line)] for line in table.splitlines()
            if line.strip().startswith(("Baseline", "+ MOG"))]
    (b_flops, b_params, b_s), (m_flops, d_flops, m_params, d_params, m_s, d_s) = nums
    assert p["baseline_gflops"] == b_flops
    assert p["gflops"] == d_flops == pytest.approx(m_flops - b_flops)
    assert p["params_m"] == d_params == pytest.approx(m_params - b_params)
    assert p["seconds"] == d_s == pytest.approx(m_s - b_s)


def test_hybrid_no_heads_variant() -> None:
    p, info = P.load_predictor(arch="cv-census", heads=None, threads=1)
    assert p.K is None and info["untrained"]
    assert "MoG heads" not in [n for n, _ in P.model_stages(p.model, p.family)]
    assert sum(x.numel() for x in p.model.refine.mog_head.parameters()) == 0
    left, right = P.synthetic_pair(64, 96)
    rec = P.profile_predictor(p, left, right, max_disp=32, repeats=1, warmup=0)
    assert "MoG-EL moments" not in [s["name"] for s in rec["stages"]]
    assert rec["stages"][0]["name"] == "coarse matching"


def test_parse_size_and_errors() -> None:
    assert P.parse_size("384x1248") == (384, 1248)
    for bad in ("384", "ax5", "10x10", "3x4x5"):
        with pytest.raises(OptionError):
            P.parse_size(bad)
    with pytest.raises(OptionError):
        P.profile_model(arch="hybrid-sgbm", size=(64, 96), pair=("a.png", "b.png"))
    with pytest.raises(OptionError):
        P.profile_model(arch="hybrid-sgbm", size=(64, 96), repeats=-1)


def test_cli_json_and_option_errors(tmp_path: pytest.TempPathFactory, capsys: pytest.CaptureFixture) -> None:
    from stereo_unc.cli.app import main

    out = tmp_path / "p.json"
    main(["profile", "--arch", "hybrid-sgbm", "--size", "64x96", "--repeats", "1", "--threads", "1",
          "--json", str(out)])
    rec = json.loads(out.read_text())
    assert set(rec) == TOP_KEYS and rec["input"]["width"] == 96
    for argv in (["profile", "--size", "12"], ["profile", "--size", "64x96", "--pair", "a.png", "b.png"],
                 ["profile", "--k", "3"], ["profile", "--arch", "hybrid-sgbm", "--json", str(out)]):
        with pytest.raises(SystemExit) as ex:
            main(argv)
        assert ex.value.code in (2, 6), argv
    err = capsys.readouterr().err
    assert "--size must be HxW" in err and "exists" in err


def test_cli_prints_architecture_and_executed_counts(capsys: pytest.CaptureFixture) -> None:
    from stereo_unc.cli.app import main

    main(["profile", "--arch", "sttr-tiny", "--size", "128x192", "--repeats", "0", "--threads", "1"])
    out = capsys.readouterr().out
    arch = re.search(r"architecture GFLOPs \(as the official code counts\): ([0-9.]+)", out)
    executed = re.search(r"executed GFLOPs \(this implementation\): ([0-9.]+)", out)
    assert arch and executed, out
    rec = P.profile_model(arch="sttr-tiny", size=(128, 192), repeats=0, threads=1)
    assert float(arch.group(1)) == pytest.approx(rec["flops"]["architecture"]["gflops"], abs=0.006)
    assert float(executed.group(1)) == pytest.approx(rec["flops"]["executed"]["gflops"], abs=0.006)
    assert rec["flops"]["differ"] and rec["flops"]["executed"]["total"] < rec["flops"]["architecture"]["total"]
    rows = {s["name"]: s for s in rec["stages"]}
    assert rows["transformer"]["flops"] > rows["transformer"]["executed_flops"]
    assert all(s["flops"] == s["executed_flops"] for n, s in rows.items() if n != "transformer")
    main(["profile", "--arch", "hybrid-sgbm", "--size", "64x96", "--repeats", "0", "--threads", "1"])
    out = capsys.readouterr().out
    assert "GFLOPs: " in out and "architecture = executed" in out and "executed GFLOPs" not in out


def test_profile_times_the_runtime_predict_would_take() -> None:
    """The default ships lite graphs: ``--runtime auto`` times the lite runtime (what ``predict`` runs), ``torch``
    the torch modules; the FLOP and parameter counts are the torch modules' either way."""
    lite = P.profile_model("default", size=(96, 160), repeats=1, warmup=0, threads=1, max_disp=32, runtime="auto")
    torch_rec = P.profile_model("default", size=(96, 160), repeats=1, warmup=0, threads=1, max_disp=32,
                                runtime="torch")
    assert lite["latency"]["runtime"] == "lite" and torch_rec["latency"]["runtime"] == "torch"
    assert lite["flops"] == torch_rec["flops"] and lite["model"]["params"] == torch_rec["model"]["params"]
    assert lite["latency"]["end_to_end"]["median_s"] > 0 and lite["latency"]["network"]["median_s"] > 0
    rows = {s["name"]: s["flops"] for s in torch_rec["stages"] if s["flops"] is not None}
    assert min(rows.values()) >= 0 and rows["refine U-Net"] > 0 and rows["uncertainty U-Net"] > 0  # by module
    assert sum(rows.values()) == torch_rec["flops"]["executed"]["total"]
    with pytest.raises(OptionError, match="no lite graphs"):
        P.profile_model(arch="hybrid-sgbm", size=(64, 96), repeats=0, threads=1, runtime="lite")
