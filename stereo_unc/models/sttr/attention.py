"""Multi-head attention with STTR's relative positional terms, computed without the W x W x C tables.

Official semantics (``MultiheadAttentionRelative``): for query i and key j of one row and one head,

    logit[i, j] = q_i . k_j + q_i . k_r(i, j) + k_j . q_r(i, j)

where ``q_r, k_r`` are the query/key projections (with bias) of the positional encoding ``P[W - 1 - i + j]``
and ``q, q_r`` are scaled by ``head_dim ** -0.5``. The official code gathers a [W, W, C] table of encodings
and projects it (O(W^2 C^2) per call) and materialises every term at full size.

Here the projections are taken once per distinct distance ([2W - 1, C]). With the queries taken in reverse
order (i' = W - 1 - i) both relative terms become Hankel matrices, ``a[i', j] = q'_i' . k_r[i' + j]`` and
``b[i', j] = k_j . q_r[i' + j]``, so each is a matrix product against a *window* of the distance table read
back through a skewed strided view (the "relative shift"). The queries (for ``a``) and the keys (for ``b``) are
split into blocks of about :data:`BLOCK` positions, and each block is multiplied only by the W + B - 1
distances it needs, instead of all 2W - 1 (about 1.1x the needed products at W = 416 instead of 2x). The two
skewed views are added into one bias buffer (``b`` read transposed, in B-long contiguous runs), and softmax and
the value product go through the fused ``scaled_dot_product_attention`` with that bias.

Work is done per head and per chunk of rows sized so the temporaries (about ``chunk_bytes``, scaled up with
the thread count, see :func:`scaled_budget`) stay in the per-core cache; at inference (no autograd) every
temporary is a reused buffer written with ``out=``.
At inference with T > 1 threads the row chunks are dealt out to T single-threaded workers (one
Python thread each, chunks sized for one core; each row is owned by one worker, so the summed logits need
no locking): no fork/join of the thread pool per small operation (384x1248 stride 3, 2 threads: transformer
31.5 -> 14.4 s).
"""

from __future__ import annotations

import math
import threading

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: bytes of temporaries per (head, chunk of rows): the two windowed relative products and the bias.
DEFAULT_CHUNK_BYTES = 3 * 2**20
#: target block length (positions) of the windowed relative products; W <= BLOCK is one block (all 2W - 1).
BLOCK = 32


def scaled_budget(nbytes: int) -> int:
    """A per-chunk byte budget scaled by the square of the intra-op thread count.

    Chunks sized for one core's cache are many small operations; with more threads each one is a fork/join
    of the whole pool, which costs more than the cache gains (measured at 2 threads on a busy 2-core machine:
    3 MB chunks 36 ms/row, 12 MB 22 ms/row at W = 416), so more threads get proportionally larger chunks.
    """
    t = max(1, torch.get_num_threads())
    return int(nbytes) * t * t


def causal_mask(w: int, device: torch.device | None = None) -> Tensor:
    """Boolean [W, W] mask that is True where key j > query i (official upper-triangular -inf mask)."""
    return torch.ones(w, w, dtype=torch.bool, device=device).triu_(1)


def block_layout(w: int, block: int = BLOCK) -> tuple[int, int]:
    """(number of blocks, block length) covering ``w`` positions with blocks of about ``block``.

    The padded length ``nb * bl`` exceeds ``w`` by less than ``nb``; one block (``bl = w``) when ``w <= block``.
    """
    nb = max(1, math.ceil(w / block))
    return nb, math.ceil(w / nb)


def _blocked(x: Tensor, nb: int, bl: int) -> Tensor:
    """[E, R, W, c] -> [E, nb, R, bl, c] (positions zero-padded to nb * bl), contiguous."""
    e, r, w, hd = x.shape
    if nb * bl > w:
        x = F.pad(x, (0, 0, 0, nb * bl - w))
    return x.view(e, r, nb, bl, hd).permute(0, 2, 1, 3, 4).contiguous()


def _windows(t: Tensor, nb: int, bl: int) -> Tensor:
    """Block p's window ``t[..., p * bl : p * bl + nb * bl + bl - 1]`` of t [E, c, L]: view [E, nb, c, window]."""
    e, hd, length = t.shape
    win = nb * bl + bl - 1
    assert (nb - 1) * bl + win <= length
    return t.as_strided((e, nb, hd, win), (t.stride(0), bl * t.stride(2), t.stride(1), t.stride(2)))


def _run_single_threaded(fn, parts: list, nthreads: int) -> None:
    """``fn(part)`` for every part at once, each in its own thread with one intra-op thread.

    The main thread takes the first part; torch's thread count is restored afterwards (it is per thread for
    OpenMP, but the MKL and ATen defaults are process-wide).
    """
    errors: list[BaseException] = []

    def work(part) -> None:
        try:
            torch.set_num_threads(1)
            fn(part)
        except BaseException as exc:  # re-raised in the caller
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(p,)) for p in parts[1:]]
    try:
        for t in threads:
            t.start()
        work(parts[0])
    finally:
        for t in threads:
            t.join()
        torch.set_num_threads(nthreads)
    if errors:
        raise errors[0]


class MultiheadAttentionRelative(nn.Module):
    """Relative-position multi-head attention, official parameter names (``in_proj_weight``, ``out_proj``)."""

    def __init__(self, embed_dim: int, num_heads: int) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} not divisible by num_heads {num_heads}")
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.head_dim = embed_dim // num_heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dim, embed_dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * embed_dim))
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)
        self.chunk_bytes = DEFAULT_CHUNK_BYTES

    def _project(self, query: Tensor, key: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        c = self.embed_dim
        if key is None:
            q, k, v = F.linear(query, self.in_proj_weight, self.in_proj_bias).chunk(3, dim=-1)
        else:
            q = F.linear(query, self.in_proj_weight[:c], self.in_proj_bias[:c])
            k, v = F.linear(key, self.in_proj_weight[c:], self.in_proj_bias[c:]).chunk(2, dim=-1)
        return q, k, v

    def _heads(self, x: Tensor, reverse: bool = False) -> Tensor:
        """[R, W, C] -> [E, R, W, c] contiguous (positions reversed if ``reverse``)."""
        r, w, _ = x.shape
        x = x.reshape(r, w, self.num_heads, self.head_dim).permute(2, 0, 1, 3)
        return x.flip(2).contiguous() if reverse else x.contiguous()

    def forward(self, query: Tensor, key: Tensor | None = None, pos: Tensor | None = None,
                causal: bool = False, need_out: bool = True,
                need_raw: bool = False) -> tuple[Tensor | None, Tensor | None]:
        """Attend along each row.

        Args:
            query: [R, W, C] (R independent rows).
            key: [R, W, C] keys = values; ``None`` for self-attention (keys = values = query).
            pos: [2W - 1, C] encodings indexed by ``d = W - 1 - i + j`` (query i, key j); ``None`` = no terms.
            causal: mask keys j > i with -inf (the last cross-attention layer).
            need_out: compute the attended values (else the first return is ``None``).
            need_raw: also return the pre-softmax logits summed over heads, [R, W, W].

        Returns:
            (out [R, W, C] or None, raw [R, W, W] or None)
        """
        r, w, c = query.shape
        e, hd = self.num_heads, self.head_dim
        scaling = float(hd) ** -0.5
        q, k, v = self._project(query, key)
        # queries reversed (i' = W - 1 - i): both relative terms are then Hankel in (i', j)
        q = self._heads(q * scaling, reverse=True)
        k = self._heads(k)
        v = self._heads(v)
        grad = torch.is_grad_enabled()
        dt, dev = q.dtype, q.device
        nb, bl = block_layout(w)
        wp = nb * bl
        win = wp + bl - 1
        qb = kb = krw = qrw = None
        if pos is not None:
            qr, kr = F.linear(pos, self.in_proj_weight[:2 * c], self.in_proj_bias[:2 * c]).chunk(2, dim=-1)
            length = (nb - 1) * bl + win  # >= 2W - 1; distances past 2W - 2 are zero padding (never read back)
            pad = (0, length - (2 * w - 1))
            kr_t = F.pad(kr.reshape(2 * w - 1, e, hd).permute(1, 2, 0), pad).contiguous()  # [E, c, L]
            qr_t = F.pad((qr * scaling).reshape(2 * w - 1, e, hd).permute(1, 2, 0), pad).contiguous()
            krw, qrw = _windows(kr_t, nb, bl), _windows(qr_t, nb, bl)  # [E, nb, c, win]
            qb, kb = _blocked(q, nb, bl), _blocked(k, nb, bl)  # [E, nb, R, bl, c]
        mask = causal_mask(w, dev).flip(0) if causal else None  # in the reversed query order
        out = torch.empty(e, r, w, hd, dtype=dt, device=dev) if need_out else None
        raw = torch.zeros(r, w, w, dtype=dt, device=dev) if need_raw else None
        per_row = (2 * wp * win + wp * wp + (w * w if need_raw else 0)) * q.element_size()
        nthreads = torch.get_num_threads()
        # inference with several threads: one single-threaded worker per thread, each on its own row chunks
        # (cache-sized for one core) -- no fork/join of the whole pool per small operation
        workers = nthreads if (not grad and nthreads > 1 and r > 1 and dev.type == "cpu") else 1
        if workers > 1:
            rc = max(1, min(math.ceil(r / workers), self.chunk_bytes // max(per_row, 1)))
        else:
            rc = max(1, min(r, scaled_budget(self.chunk_bytes) // max(per_row, 1)))
        chunks = [(r0, min(rc, r - r0)) for r0 in range(0, r, rc)]
        workers = min(workers, len(chunks))

        def run(mine: list[tuple[int, int]]) -> None:
            nonlocal raw
            bufs: dict[int, tuple[Tensor, Tensor, Tensor]] = {}
            for h in range(e):
                for r0, n in mine:
                    qs, ks, vs = q[h:h + 1, r0:r0 + n], k[h:h + 1, r0:r0 + n], v[h:h + 1, r0:r0 + n]
                    bias = None
                    if qb is not None and kb is not None and krw is not None and qrw is not None:
                        qh = qb[h, :, r0:r0 + n].reshape(nb, n * bl, hd)
                        kh = kb[h, :, r0:r0 + n].reshape(nb, n * bl, hd)
                        if grad:
                            a_, b_ = torch.bmm(qh, krw[h]), torch.bmm(kh, qrw[h])
                            bias_full = None
                        else:
                            if n not in bufs:
                                bufs[n] = (torch.empty(nb, n * bl, win, dtype=dt, device=dev),
                                           torch.empty(nb, n * bl, win, dtype=dt, device=dev),
                                           torch.empty(n, wp, wp, dtype=dt, device=dev))
                            a_, b_, bias_full = bufs[n]
                            torch.bmm(qh, krw[h], out=a_)
                            torch.bmm(kh, qrw[h], out=b_)
                        # a[n, (p, s), (p2, s2)] = a_[p, n, s, s + p2 bl + s2]; b likewise with (i', j) swapped
                        sa = (bl * win, n * bl * win, win + 1, bl, 1)  # strides of (n, p, s, p2, s2)
                        av = a_.as_strided((n, nb, bl, nb, bl), sa)
                        bv = b_.as_strided((n, nb, bl, nb, bl), (bl * win, bl, 1, n * bl * win, win + 1))
                        if bias_full is None:
                            bias_full = (av + bv).reshape(n, wp, wp)
                        else:
                            torch.add(av, bv, out=bias_full.view(n, nb, bl, nb, bl))
                        bias = bias_full[None, :, :w, :w]
                    if need_raw or mask is not None:
                        logits = torch.matmul(qs, ks.transpose(-1, -2))
                        if bias is not None:
                            logits = logits + bias if grad else logits.add_(bias)
                        if mask is not None:
                            logits = (logits.masked_fill(mask, float("-inf")) if grad
                                      else logits.masked_fill_(mask, float("-inf")))
                        if raw is not None:
                            if grad:
                                raw = raw.index_add(0, torch.arange(r0, r0 + n, device=dev), logits[0])
                            else:
                                raw[r0:r0 + n] += logits[0]
                        if out is not None:
                            out[h:h + 1, r0:r0 + n] = torch.matmul(torch.softmax(logits, dim=-1), vs)
                    elif out is not None:  # the fused (flash) CPU kernel
                        out[h:h + 1, r0:r0 + n] = F.scaled_dot_product_attention(qs, ks, vs, attn_mask=bias,
                                                                                 scale=1.0)

        if workers > 1:
            _run_single_threaded(run, [chunks[i::workers] for i in range(workers)], nthreads)
        else:
            run(chunks)
        if raw is not None:
            raw = raw.flip(1)
        if out is not None:
            out = F.linear(out.flip(2).permute(1, 2, 0, 3).reshape(r, w, c), self.out_proj.weight,
                           self.out_proj.bias)
        return out, raw


def attention_reference(mha: MultiheadAttentionRelative, query: Tensor, key: Tensor | None,
                        pos: Tensor | None, causal: bool = False) -> tuple[Tensor, Tensor]:
    """The official computation, term by term with gathered [W, W, C] tables (slow; for tests).

    Same arguments as :meth:`MultiheadAttentionRelative.forward`; returns (out [R, W, C], raw [R, W, W]).
    """
    r, w, c = query.shape
    e, hd = mha.num_heads, mha.head_dim
    q, k, v = mha._project(query, key)
    scaling = float(hd) ** -0.5
    q = (q * scaling).view(r, w, e, hd)
    k = k.view(r, w, e, hd)
    v = v.view(r, w, e, hd)
    attn = torch.einsum("nwec,nvec->newv", q, k)
    if pos is not None:
        idx = (torch.arange(w - 1, -1, -1, device=query.device)[:, None]
               + torch.arange(w, device=query.device)[None]).reshape(-1)
        pe = pos.index_select(0, idx).view(w, w, c)
        q_r, k_r = F.linear(pe, mha.in_proj_weight[:2 * c], mha.in_proj_bias[:2 * c]).chunk(2, dim=-1)
        q_r = (q_r * scaling).reshape(w, w, e, hd)
        k_r = k_r.reshape(w, w, e, hd)
        attn = attn + torch.einsum("nwec,wvec->newv", q, k_r) + torch.einsum("nvec,wvec->newv", k, q_r)
    if causal:
        attn = attn.masked_fill(causal_mask(w, query.device), float("-inf"))
    raw = attn.sum(1)
    out = torch.einsum("newv,nvec->nwec", torch.softmax(attn, -1), v).reshape(r, w, c)
    return F.linear(out, mha.out_proj.weight, mha.out_proj.bias), raw
