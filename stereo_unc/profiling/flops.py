"""FLOPs of one forward pass: what this implementation executes, and what the architecture computes.

**Executed** (``torch.utils.flop_counter.FlopCounterMode`` over ``Predictor.forward``'s computation):
convolutions (incl. transposed), matrix products (``mm``, ``addmm``, ``bmm``, ``baddbmm``; ``einsum`` lowers
to them) and fused attention; a multiply-add is 2 FLOPs. On CPU, ``FlopCounterMode`` has no formula for the
fused CPU attention kernel (``aten._scaled_dot_product_flash_attention_for_cpu``, which
``F.scaled_dot_product_attention`` uses there) and would count it as 0: :func:`flop_counter` adds one (2 FLOPs
per multiply-add of ``q k^T`` and of ``p v``), so CPU and meta-device counts agree.

**Architecture**: the same counter's rules applied to the network as its reference code computes it,
derived from the layer shapes alone (no forward pass). The official STTR code
(github.com/mli0603/stereo-transformer; it ships no FLOP counter of its own) computes, in every attention call,
the projection of a gathered W' x W' table of relative encodings (``module/attention.py``: ``index_select``
then ``F.linear`` of the [W', W', C] table), four W' x W' products per head (``q k^T``, ``q k_r``, ``k q_r``
by ``einsum``, ``attn v`` by ``bmm``) and the output projection, in all three calls of every layer, including
the last layer's left-view update whose output it discards. This implementation projects the 2W' - 1
distinct encodings once per call, multiplies windows of them, and skips that unused update, so its
transformer executes less. :func:`sttr_architecture_flops` counts the official network stage by stage
(backbone, tokenizer and context adjustment layer run the same convolutions here as there); the MoG-EL heads,
which the official network does not have, count as executed. The hybrid models have no other reference code:
their architecture count is the executed count.

Not counted in either: elementwise work (activations, normalisation, softmax, Sinkhorn's log-sum-exp
iterations, the soft-census transform and the bilinear warps of the local cost, interpolation), SGBM (OpenCV
C++, timed but not counted) and the MoG-EL moments post-processing (timed).
"""

from __future__ import annotations

import copy
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from stereo_unc.errors import OptionError
from stereo_unc.models.stacks import WRAPPERS, model_path

#: outermost module names of the conv stacks called alone
_STACK_ROOTS = frozenset(WRAPPERS)

COUNTED = ("convolutions (incl. transposed), matrix products (mm, addmm, bmm, baddbmm; einsum lowers to them) "
           "and fused attention (scaled_dot_product_attention; CPU kernel formula added here); a multiply-add = "
           "2 FLOPs (torch.utils.flop_counter.FlopCounterMode); causal masks counted in full")
NOT_COUNTED = ("elementwise ops (activations, normalisation, softmax, Sinkhorn log-sum-exp iterations, "
               "soft-census transform, bilinear warps / interpolation)",
               "SGBM (OpenCV C++): timed, not counted",
               "MoG-EL moments post-processing (stereo_unc.mogel): timed, not counted")
#: how the architecture count is made, per model family
ARCHITECTURE_BASIS = {
    "sttr": ("the official code's computation (mli0603/stereo-transformer) from the layer shapes: every attention "
             "call projects the gathered W'xW' table of relative encodings and forms all four W'xW' products per "
             "head, in all 3 calls of every layer (the last layer's unused left-view update included); the "
             "official convolutions; MoG-EL heads (not in the official network) as executed"),
    "hybrid": "no reference code besides this implementation: the architecture count is the executed count",
}


# ------------------------------------------------------------------------------------------------ executed


def _sdpa_cpu_flop(query_shape: Sequence[int], key_shape: Sequence[int], value_shape: Sequence[int],
                   *args: Any, out_shape: Any = None, **kwargs: Any) -> int:
    """FLOPs of ``softmax(q k^T) v``, q [..., Lq, E], k [..., Lk, E], v [..., Lk, Ev]: 2 per multiply-add."""
    batch = math.prod(query_shape[:-2])
    lq, e = query_shape[-2], query_shape[-1]
    lk, ev = key_shape[-2], value_shape[-1]
    return 2 * batch * lq * lk * e + 2 * batch * lq * lk * ev


def flop_counter() -> FlopCounterMode:
    """A silent ``FlopCounterMode`` that also counts the fused CPU attention kernel."""
    aten = torch.ops.aten
    mapping: dict[Any, Any] = {}
    if hasattr(aten, "_scaled_dot_product_flash_attention_for_cpu"):
        mapping[aten._scaled_dot_product_flash_attention_for_cpu] = _sdpa_cpu_flop
    return FlopCounterMode(display=False, custom_mapping=mapping)


def count_flops(fn: Callable[[], Any]) -> tuple[int, dict[str, int], dict[str, int]]:
    """Run ``fn()`` under the FLOP counter (no grad).

    Returns (total, per module path, per op). Module paths are relative to the outermost module called
    (``""`` is that module; its class name is stripped from ``FlopCounterMode``'s keys), or, where that is one of
    the model's conv stacks called alone (stereo_unc.cue_hybrid.forward under torch), the model's path.
    """
    with torch.no_grad(), flop_counter() as fc:
        fn()
    counts = fc.get_flop_counts()
    by_op: dict[str, int] = defaultdict(int)
    for op, n in counts.get("Global", {}).items():
        by_op[str(op).removeprefix("aten.")] += int(n)
    by_module: dict[str, int] = {}
    for key, ops in counts.items():
        if key == "Global":
            continue
        root, _, rest = key.partition(".")
        if root in _STACK_ROOTS:  # a conv stack called alone (stereo_unc.models.stacks): the model's own path
            if not rest and f"{root}.{WRAPPERS[root][1]}" in counts:
                continue  # the wrapper itself: the same count as the stack it wraps
            # (a stack run through a method, CueHead.half, is not called: the wrapper's count is the stack's)
            rest = model_path(key)
        by_module[rest] = by_module.get(rest, 0) + sum(int(v) for v in ops.values())
    return int(fc.get_total_flops()), by_module, dict(by_op)


def count_network(predictor: Any, left: np.ndarray, right: np.ndarray, max_disp: int,
                  prior: tuple[torch.Tensor, torch.Tensor] | None, flops_device: str) -> dict[str, Any]:
    """Executed FLOPs of one forward pass, on the meta device (STTR, no compute) or the predictor's device.

    ``flops_device``: ``"meta"``, ``"device"`` or ``"auto"`` (meta for STTR). Returns ``{"total", "by_module",
    "by_op", "counted_on"}``.
    """
    from stereo_unc.inference.predictor import to_tensor
    from stereo_unc.models import api

    model = predictor.model
    where = flops_device
    if where == "auto":
        where = "meta" if predictor.family == "sttr" else "device"
    if where == "meta":
        if predictor.family != "sttr":
            raise OptionError("FLOP counting on the meta device works for STTR models only "
                              "(the hybrid models read tensor values on the host)")
        mm = copy.deepcopy(model).to("meta")
        if hasattr(mm, "set_chunk_bytes"):
            mm.set_chunk_bytes(2**62)  # no memory on meta: one chunk per head (same FLOPs, fewer calls)
        lt = torch.empty((1, 3, *left.shape[:2]), device="meta")
        rt = torch.empty_like(lt)
        kw: dict[str, Any] = {"max_disp": max_disp, "downsample": predictor.downsample}

        def run() -> Any:
            return api.forward(mm, lt, rt, **kw)
        counted_on = "meta"
    else:
        lt, rt = to_tensor(left, predictor.device), to_tensor(right, predictor.device)

        def run() -> Any:
            return predictor.forward(lt, rt, max_disp, prior)
        counted_on = str(predictor.device)
    total, by_module, by_op = count_flops(run)
    return {"total": total, "by_module": by_module, "by_op": by_op, "counted_on": counted_on}


# -------------------------------------------------------------------------------------------- architecture


def _conv(n: int, cin: int, cout: int, k: int, h: int, w: int) -> int:
    """FLOPs of a k x k convolution over an h x w grid (the output grid; the input grid for a transposed one)."""
    return 2 * n * cin * cout * k * k * h * w


def _half(size: int) -> int:
    """Output size of a stride-2 convolution (3x3 with padding 1, or 1x1 without): ``ceil(size / 2)``."""
    return (size - 1) // 2 + 1


def _dense_block(n: int, layers: int, cin: int, growth: int, h: int, w: int, bn_size: int = 4) -> int:
    """A DenseNet block: per layer a 1x1 conv to ``bn_size * growth`` channels and a 3x3 conv to ``growth``."""
    return sum(_conv(n, cin + i * growth, bn_size * growth, 1, h, w) + _conv(n, bn_size * growth, growth, 3, h, w)
               for i in range(layers))


def sttr_backbone_flops(images: int, height: int, width: int) -> int:
    """FLOPs of STTR's ``SppBackbone`` on ``images`` images (both views: 2N) of ``height`` x ``width``.

    Stem at 1/2 (3 -> 16 stride 2, 16 -> 16, 16 -> 32), ResNet basic blocks at 1/4 (3 x 64 ch) and 1/8 (3 x 128 ch;
    the first of each with a 1x1 stride-2 shortcut), and four 1x1 convs 128 -> 32 on the 1/8 map average-pooled
    by 16, 8, 4 and 2.
    """
    n = int(images)
    h2, w2 = _half(height), _half(width)
    f = _conv(n, 3, 16, 3, h2, w2) + _conv(n, 16, 16, 3, h2, w2) + _conv(n, 16, 32, 3, h2, w2)
    h, w, cin = h2, w2, 32
    for planes in (64, 128):
        h, w = _half(h), _half(w)
        f += _conv(n, cin, planes, 3, h, w) + _conv(n, planes, planes, 3, h, w) + _conv(n, cin, planes, 1, h, w)
        f += 4 * _conv(n, planes, planes, 3, h, w)  # two more blocks of two convs
        cin = planes
    f += sum(_conv(n, 128, 32, 1, h // k, w // k) for k in (16, 8, 4, 2))
    return f


def sttr_tokenizer_flops(images: int, height: int, width: int, hidden: int, up_dim: int, final_convs: int,
                         growth: int = 4, block_layers: int = 4,
                         backbone_channels: tuple[int, int, int] = (64, 128, 128)) -> int:
    """FLOPs of STTR's tokenizer (the expanding path) on ``images`` images of ``height`` x ``width``.

    A dense block on the 1/16 pyramid; transposed 3x3 stride-2 convs up to 1/8 and 1/4, each followed by a dense
    block on [upsampled, backbone skip]; two transposed convs to full resolution (the second on the first's
    uncropped 2h + 1 grid), then ``final_convs`` 3x3 convs at full resolution on [upsampled, image]. Transposed
    convolutions count on their input grid (as FlopCounterMode does).
    """
    n = int(images)
    c4, c8, c16 = backbone_channels
    new = growth * block_layers
    h4, w4 = _half(_half(height)), _half(_half(width))
    h8, w8 = _half(h4), _half(w4)
    h16, w16 = math.ceil(height / 16), math.ceil(width / 16)
    f = _dense_block(n, block_layers, c16, growth, h16, w16)
    f += _conv(n, new, new, 3, h16, w16) + _dense_block(n, block_layers, new + c8, growth, h8, w8)
    f += _conv(n, new, new, 3, h8, w8) + _dense_block(n, block_layers, new + c4, growth, h4, w4)
    f += _conv(n, new, up_dim, 3, h4, w4) + _conv(n, up_dim, up_dim, 3, 2 * h4 + 1, 2 * w4 + 1)
    f += _conv(n, up_dim + 3, hidden, 3, height, width) + (final_convs - 1) * _conv(n, hidden, hidden, 3, height, width)
    return f


def sttr_cal_flops(n: int, height: int, width: int, blocks: int, features: int, expansion: int) -> int:
    """FLOPs of STTR's context adjustment layer at full resolution (all 3x3 convs): disparity path 4 -> F,
    ``blocks`` x (F + 1 -> F x expansion -> F), F -> 1; occlusion path 4 -> F, 3 x (F -> F), F -> 1."""
    def c(cin: int, cout: int) -> int:
        return _conv(n, cin, cout, 3, height, width)

    f, e = features, features * expansion
    disp = c(4, f) + blocks * (c(f + 1, e) + c(e, f)) + c(f, 1)
    occ = c(4, f) + 3 * c(f, f) + c(f, 1)
    return disp + occ


def sttr_attention_call_flops(rows: int, width: int, channels: int) -> int:
    """FLOPs of one official ``MultiheadAttentionRelative`` call on ``rows`` rows of ``width`` tokens.

    Per row: q, k, v in-projections (3C outputs) and the output projection (C) of every token; per call: the
    projection of the gathered [W', W', C] encoding table to q_r, k_r (2C outputs, shared by the rows); per row
    and head: ``q k^T``, ``q k_r``, ``k q_r`` and ``attn v``, W' x W' x head_dim multiply-adds each (summed over
    the heads: W' x W' x C). 2 FLOPs per multiply-add. The head count cancels out.
    """
    r, w, c = int(rows), int(width), int(channels)
    projections = 2 * r * w * c * (3 * c + c)
    encoding_table = 2 * w * w * c * (2 * c)
    products = 4 * (2 * r * w * w * c)
    return projections + encoding_table + products


def sttr_transformer_flops(rows: int, width: int, channels: int, layers: int) -> int:
    """FLOPs of the official STTR transformer: ``layers`` x (self-attention on the 2 x ``rows`` rows of both
    views, cross-attention right <- left, cross-attention left <- right on ``rows`` rows each).

    ``rows`` = N x H' (token rows of one view), ``width`` = W' (tokens per row), ``channels`` = C.
    """
    per_layer = (sttr_attention_call_flops(2 * rows, width, channels)
                 + 2 * sttr_attention_call_flops(rows, width, channels))
    return int(layers) * per_layer


def token_grid(height: int, width: int, stride: int) -> tuple[int, int]:
    """(H', W'): the number of token rows and columns, ``len(arange(stride // 2, size, stride))`` each."""
    s = int(stride)
    return len(range(s // 2, int(height), s)), len(range(s // 2, int(width), s))


def sttr_architecture_flops(cfg: Any, height: int, width: int, stride: int | None = None, n: int = 1
                            ) -> dict[str, int]:
    """FLOPs of the STTR network of ``cfg`` (an ``STTRConfig``) as the official code computes it, per stage path.

    ``n`` pairs of ``height`` x ``width`` at attention ``stride`` (default ``cfg.downsample``). Keys are the stage
    module paths: ``backbone``, ``tokenizer``, ``pos_encoder`` and ``regression_head`` (no counted ops: sines,
    Sinkhorn), ``transformer``, ``regression_head.cal``. MoG-EL heads are not part of the official network.
    """
    rows, cols = token_grid(height, width, int(stride or cfg.downsample))
    return {
        "backbone": sttr_backbone_flops(2 * n, height, width),
        "tokenizer": sttr_tokenizer_flops(2 * n, height, width, cfg.channel_dim, cfg.up_dim, cfg.tokenizer_final_convs),
        "pos_encoder": 0,
        "transformer": sttr_transformer_flops(n * rows, cols, cfg.channel_dim, cfg.num_attn_layers),
        "regression_head": 0,
        "regression_head.cal": sttr_cal_flops(n, height, width, cfg.cal_num_blocks, cfg.cal_feat_dim,
                                              cfg.cal_expansion_ratio),
    }


def architecture_stage_flops(model: nn.Module | None, family: str, executed: dict[str, float], height: int,
                             width: int, stride: int | None) -> dict[str, float]:
    """Per stage path (exclusive, residual under ``""``): the architecture's count, given the executed one.

    STTR: the official stages from :func:`sttr_architecture_flops` (batch 1); the MoG-EL heads (not in the
    official network) and any residual as executed. Other families: as executed.
    """
    out = dict(executed)
    if model is not None and family == "sttr":
        for path, v in sttr_architecture_flops(model.cfg, height, width, stride).items():
            if path in out:
                out[path] = float(v)
    return out
