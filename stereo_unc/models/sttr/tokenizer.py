"""Tokenizer: the expanding (DenseNet-style) path that turns backbone features into full-resolution tokens.

Official layout and names (``bottle_neck``, ``up.i``, ``dense_block.i``). The last stage runs at full
resolution; only the tokens at the sampled rows/columns are returned (its batch-norm statistics still come
from every pixel, as in the official model, so the values are identical).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .backbone import PairBatchNorm2d


class DenseLayer(nn.Module):
    """BN-ReLU-conv1x1-BN-ReLU-conv3x3 (torchvision ``_DenseLayer`` names)."""

    def __init__(self, cin: int, growth: int, bn_size: int) -> None:
        super().__init__()
        self.norm1 = PairBatchNorm2d(cin)
        self.relu1 = nn.ReLU(inplace=True)
        self.conv1 = nn.Conv2d(cin, bn_size * growth, 1, 1, bias=False)
        self.norm2 = PairBatchNorm2d(bn_size * growth)
        self.relu2 = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(bn_size * growth, growth, 3, 1, 1, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        """New ``growth`` channels from the concatenated input."""
        return self.conv2(self.relu2(self.norm2(self.conv1(self.relu1(self.norm1(x))))))


class DenseBlock(nn.Module):
    """``num_layers`` dense layers; returns only the new channels (what the official tokenizer keeps)."""

    def __init__(self, num_layers: int, cin: int, growth: int, bn_size: int = 4) -> None:
        super().__init__()
        for i in range(num_layers):
            self.add_module(f"denselayer{i + 1}", DenseLayer(cin + i * growth, growth, bn_size))

    def forward(self, x: Tensor) -> Tensor:
        """[2N, cin, h, w] -> [2N, num_layers * growth, h, w]."""
        feats = [x]
        for layer in self.children():
            feats.append(layer(torch.cat(feats, 1) if len(feats) > 1 else x))
        return torch.cat(feats[1:], 1)


def copy_rows(dst: Tensor, src: Tensor) -> Tensor:
    """``dst.copy_(src)`` for [N, C, H, W] tensors, one image row at a time; returns ``dst``.

    Between channels-last and channels-first layouts the copy is a transposition; done whole, PyTorch's strided
    copy runs out of cache (about 6x slower at 128 channels x 512 columns); row by row each piece fits.
    Falls back to one ``copy_`` when autograd records the copy or the layouts already agree.
    """
    if (src.dim() != 4 or (torch.is_grad_enabled() and src.requires_grad)
            or (src.stride(1) == 1) == (dst.stride(1) == 1)):
        return dst.copy_(src)
    for r in range(src.shape[2]):
        dst[:, :, r].copy_(src[:, :, r])
    return dst


def to_layout(x: Tensor, channels_last: bool) -> Tensor:
    """``x`` [N, C, H, W] in channels-last or channels-first memory (a row-wise copy when it changes)."""
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    if x.is_contiguous(memory_format=fmt):
        return x
    return copy_rows(torch.empty_like(x, memory_format=fmt), x)


def center_crop(x: Tensor, h: int, w: int) -> Tensor:
    """Crop the centre h x w of x (official ``center_crop``)."""
    y0, x0 = (x.shape[-2] - h) // 2, (x.shape[-1] - w) // 2
    return x[..., y0:y0 + h, x0:x0 + w]


class TransitionUp(nn.Module):
    """Transposed-conv upsampling by 2 (one ConvT) or by 4 (ConvT, BN, ConvT)."""

    def __init__(self, cin: int, cout: int, scale: int = 2) -> None:
        super().__init__()
        if scale == 2:
            self.convTrans: nn.Module = nn.ConvTranspose2d(cin, cout, 3, 2, 0, bias=True)
        elif scale == 4:
            self.convTrans = nn.Sequential(nn.ConvTranspose2d(cin, cout, 3, 2, 0, bias=False),
                                           PairBatchNorm2d(cout),
                                           nn.ConvTranspose2d(cout, cout, 3, 2, 0, bias=True))
        else:
            raise ValueError(f"scale must be 2 or 4, got {scale}")

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        """Upsample x, crop to the skip's size, concatenate [up, skip] (contiguous, channels-first).

        The transposed convolutions run on channels-last input: oneDNN's NHWC deconvolution gives bit-identical
        values about twice as fast as the NCHW one (which also reorders its full-size output); the crop and
        concatenation then write the channels-first result in one copy.
        """
        if isinstance(self.convTrans, nn.Sequential):  # ConvT, BN, ConvT: the BN stays channels-first
            up = to_layout(self.convTrans[0](to_layout(x, True)), False)
            up = self.convTrans[2](to_layout(self.convTrans[1](up), True))
        else:
            up = self.convTrans(to_layout(x, True))
        up = center_crop(up, skip.shape[-2], skip.shape[-1])
        n, cu, h, w = up.shape
        out = torch.empty(n, cu + skip.shape[1], h, w, dtype=up.dtype, device=up.device)
        if torch.is_grad_enabled() and (up.requires_grad or skip.requires_grad):
            return torch.cat([up.contiguous(), skip], 1)
        copy_rows(out[:, :cu], up)
        out[:, cu:].copy_(skip)
        return out


class DoubleConv(nn.Module):
    """(conv3x3-BN-ReLU) x ``n`` at full resolution (official: n = 2, ``double_conv.{0,1,3,4}``)."""

    def __init__(self, cin: int, cout: int, n: int = 2) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(n):
            layers += [nn.Conv2d(cin if i == 0 else cout, cout, 3, padding=1, bias=False),
                       PairBatchNorm2d(cout), nn.ReLU(inplace=True)]
        self.double_conv = nn.Sequential(*layers)

    def forward(self, x: Tensor, rows: Tensor | None = None, cols: Tensor | None = None) -> Tensor:
        """Full-resolution stack; the final ReLU is applied only at the sampled rows/cols (if given).

        Evenly spaced rows/cols (the model's ``arange(s // 2, size, s)``) are taken as a strided view instead
        of a gather over the full-resolution map.
        """
        mods = list(self.double_conv)
        for m in mods[:-1]:
            x = m(x)
        for dim, idx in ((3, cols), (2, rows)):
            if idx is None:
                continue
            step = _as_slice(idx, x.shape[dim])
            x = x.index_select(dim, idx) if step is None else x.narrow(dim, 0, x.shape[dim])[
                (slice(None),) * dim + (step,)]
        return mods[-1](x.contiguous())


def _as_slice(idx: Tensor, size: int) -> slice | None:
    """``idx`` as an equivalent slice when it is an increasing arithmetic progression within [0, size)."""
    if idx.dim() != 1 or idx.numel() == 0 or idx.device.type == "meta":
        return None
    vals = idx.tolist()
    start = vals[0]
    step = vals[1] - vals[0] if len(vals) > 1 else 1
    if step < 1 or start < 0 or vals[-1] >= size or vals != list(range(start, start + step * len(vals), step)):
        return None
    return slice(start, start + step * (len(vals) - 1) + 1, step)


class Tokenizer(nn.Module):
    """Expanding path: 1/16 -> 1/8 -> 1/4 -> full resolution, DenseNet blocks (growth 4, 4 layers each)."""

    def __init__(self, hidden_dim: int, up_dim: int | None = None, final_convs: int = 2,
                 backbone_channels: tuple[int, int, int] = (64, 128, 128), growth: int = 4,
                 block_layers: int = 4) -> None:
        super().__init__()
        up_dim = hidden_dim if up_dim is None else up_dim
        c4, c8, c16 = backbone_channels
        new = growth * block_layers
        self.bottle_neck = DenseBlock(block_layers, c16, growth)
        self.up = nn.ModuleList([TransitionUp(new, new), TransitionUp(new, new),
                                 TransitionUp(new, up_dim, 4)])
        self.dense_block = nn.ModuleList([DenseBlock(block_layers, new + c8, growth),
                                          DenseBlock(block_layers, new + c4, growth),
                                          DoubleConv(up_dim + 3, hidden_dim, final_convs)])

    def forward(self, image: Tensor, f4: Tensor, f8: Tensor, f16: Tensor, rows: Tensor | None = None,
                cols: Tensor | None = None) -> Tensor:
        """Backbone features of the stacked pair -> tokens [2N, C, len(rows), len(cols)]."""
        out = self.bottle_neck(f16)
        out = self.dense_block[0](self.up[0](out, f8))
        out = self.dense_block[1](self.up[1](out, f4))
        hs = self.up[2](out, image)
        return self.dense_block[2](hs, rows, cols)
