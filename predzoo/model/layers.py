"""Small building blocks shared by the encoder and the decoders.

The masking helpers exist because the public reference adds float 0/1 masks to logits and lets rows
with no valid entry become NaN; here every mask is boolean and an empty row yields exact zeros.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def masked_softmax(logits: Tensor, mask: Tensor, dim: int = -1) -> Tensor:
    """Softmax over the entries where ``mask`` is True; all-masked rows give all zeros (not NaN).

    Masked entries get exactly zero weight and zero gradient, so whatever they hold has no influence.
    """
    logits = logits.masked_fill(~mask, float("-inf"))
    peak = logits.amax(dim, keepdim=True).detach()
    peak = torch.where(torch.isfinite(peak), peak, torch.zeros_like(peak))
    weights = torch.exp(logits - peak)  # exp(-inf) == 0 at masked entries
    total = weights.sum(dim, keepdim=True)  # >= 1 wherever a row has a valid entry
    return weights / torch.where(total > 0, total, torch.ones_like(total))


def masked_log_softmax(logits: Tensor, mask: Tensor, dim: int = -1) -> Tensor:
    """Log-softmax over the entries where ``mask`` is True: −inf at masked entries, never NaN (a fully
    masked row is all −inf), and no gradient reaches masked entries."""
    peak = logits.masked_fill(~mask, float("-inf")).amax(dim, keepdim=True).detach()
    peak = torch.where(torch.isfinite(peak), peak, torch.zeros_like(peak))
    shifted = (logits - peak).masked_fill(~mask, float("-inf"))
    total = shifted.exp().sum(dim, keepdim=True)
    return shifted - torch.where(total > 0, total, torch.ones_like(total)).log()


def segment_log_softmax(x: Tensor, index: Tensor, num_segments: int) -> Tensor:
    """Log-softmax of ``x`` (E,) within the groups given by ``index`` (E,), e.g. a node's out-edges."""
    peak = torch.full((num_segments,), float("-inf"), dtype=x.dtype, device=x.device)
    peak = peak.scatter_reduce(0, index, x.detach(), reduce="amax", include_self=True)
    shifted = x - peak[index]
    total = torch.zeros(num_segments, dtype=x.dtype, device=x.device).index_add(0, index, shifted.exp())
    return shifted - total.clamp_min(torch.finfo(x.dtype).tiny).log()[index]


def random_like(
    kind: str, shape: tuple[int, ...], like: Tensor, generator: torch.Generator | None = None
) -> Tensor:
    """``torch.rand`` (``kind="uniform"``) or ``torch.randn`` (``"normal"``) on ``like``'s device and dtype.

    The draw happens on the generator's own device, so a CPU generator (what a seeded training loop
    usually holds) gives the same numbers whether the model runs on the CPU or a GPU.
    """
    draw = torch.rand if kind == "uniform" else torch.randn
    device = generator.device if generator is not None else like.device
    out = draw(shape, generator=generator, device=device, dtype=like.dtype)
    return out.to(like.device, non_blocking=True)


def sample_from_cdf(
    cdf: Tensor, num_samples: int | None = None, generator: torch.Generator | None = None
) -> Tensor:
    """Inverse-CDF draws from running sums ``cdf`` (..., C) of non-negative weights.

    :param num_samples: draws per row; ``None`` for one draw without the trailing dim.
    :returns: ``(..., num_samples)`` or ``(...)`` int64 indices. A zero-weight entry is never drawn; a row
        of zeros returns an arbitrary valid index (callers mask such rows).
    """
    n = 1 if num_samples is None else num_samples
    u = random_like("uniform", (*cdf.shape[:-1], n), cdf, generator)
    idx = invert_cdf(cdf, u)
    return idx.squeeze(-1) if num_samples is None else idx


def invert_cdf(cdf: Tensor, u: Tensor) -> Tensor:
    """``(..., n)`` indices drawn by uniforms ``u`` (..., n) in [0, 1) from running sums ``cdf`` (..., C)."""
    total = cdf[..., -1:]
    u = u * total
    u = torch.minimum(u, torch.nextafter(total, torch.zeros_like(total)))  # keep u < total after rounding
    if cdf.shape[-1] <= 16 and u.shape[-1] == 1:  # a few outgoing edges: counting beats a binary search
        idx = (cdf <= u).sum(-1, keepdim=True)
    else:
        idx = torch.searchsorted(cdf.contiguous(), u.contiguous(), right=True)
    return idx.clamp_max(cdf.shape[-1] - 1)


def sample_categorical(
    probs: Tensor, num_samples: int | None = None, generator: torch.Generator | None = None
) -> Tensor:
    """Draw indices from unnormalised, non-negative weights ``probs`` (..., C) over the last dim.

    See :func:`sample_from_cdf`; a zero-weight entry is never drawn.
    """
    return sample_from_cdf(probs.cumsum(-1), num_samples, generator)


def unique_rows(x: Tensor) -> tuple[Tensor, Tensor]:
    """Distinct rows of a small-valued int64 matrix and the inverse index, without ``unique(dim=0)``.

    Values (all ≥ −1) are bit-packed into as few int64 words per row as they fit, then the words are
    sorted lexicographically by stable argsorts; exact, and far faster than ``torch.unique(dim=0)``, which
    compares rows one by one on the CPU.

    :param x: ``(R, C)`` int64, values ≥ −1.
    :returns: ``(U, C)`` distinct rows (in lexicographic order of the packed words) and ``(R,)`` indices
        into them.
    """
    r, c = x.shape
    v = x + 1
    bits = max(1, int(v.max()).bit_length()) if r else 1
    per_word = max(1, 63 // bits)
    words = []
    for start in range(0, c, per_word):
        key = torch.zeros(r, dtype=torch.long, device=x.device)
        for j in range(start, min(c, start + per_word)):
            key = (key << bits) | v[:, j]
        words.append(key)
    order = torch.arange(r, device=x.device)
    for key in reversed(words):
        order = order[torch.argsort(key[order], stable=True)]
    packed = torch.stack(words, -1)[order]
    new = torch.ones(r, dtype=torch.bool, device=x.device)
    new[1:] = (packed[1:] != packed[:-1]).any(-1)
    group = new.long().cumsum(0) - 1
    inverse = torch.empty_like(group).scatter_(0, order, group)
    return x[order[new]], inverse


def sinusoidal_positions(length: int, dim: int, device: torch.device | None = None) -> Tensor:
    """``(length, dim)`` fixed sine/cosine position codes (Vaswani et al., 2017): order along a path."""
    pos = torch.arange(length, dtype=torch.float32, device=device)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32, device=device) * (-math.log(10000.0) / dim))
    out = torch.zeros(length, dim, device=device)
    out[:, 0::2] = torch.sin(pos * freq)
    out[:, 1::2] = torch.cos(pos * freq)[:, : dim // 2]
    return out


#: parts of a :class:`ConcatLinear` given where they live: ``{part: (x, index of each row into x, or None)}``
SharedParts = Mapping[int, tuple[Tensor, Tensor | None]]
#: parts given per row: ``{part: x}``
RowParts = Mapping[int, Tensor]


class ConcatLinear(nn.Module):
    """``Linear(concat(x_1, ..., x_n))`` without materialising the concatenation.

    The weight is split by input so each part can be projected at its own granularity (per batch element,
    per node, per sample) and the results broadcast-added: the same parameters and result as one
    ``nn.Linear(sum(in_dims), out_dim)``, at a fraction of the cost when parts repeat.

    Shapes:
        - **input:** parts ``(*, d_i)``, broadcastable against each other
        - **output:** ``(*, out_dim)``
    """

    def __init__(self, in_dims: Sequence[int], out_dim: int) -> None:
        super().__init__()
        self.in_dims = tuple(int(d) for d in in_dims)
        self.linear = nn.Linear(sum(self.in_dims), out_dim)
        self._starts = [sum(self.in_dims[:i]) for i in range(len(self.in_dims))]

    def project(self, i: int, x: Tensor) -> Tensor:
        """Part ``i``'s share of the output, without bias."""
        return x @ self.weight_of(i).T

    def weight_of(self, i: int) -> Tensor:
        """``(out_dim, d_i)`` the columns of the weight that multiply part ``i``."""
        start = self._starts[i]
        return self.linear.weight[:, start : start + self.in_dims[i]]

    def gathered(self, *parts: tuple[Tensor, Tensor]) -> Tensor:
        """The layer on rows whose parts are looked up: each ``(x_i, index_i)`` projects part ``i`` once
        per row of ``x_i`` and gathers it by ``index_i``; the same as :meth:`forward` on
        ``x_i[index_i]``, at the cost of the (fewer) rows where the parts live."""
        if len(parts) != len(self.in_dims):
            raise ValueError(f"{self!r} takes {len(self.in_dims)} inputs, got {len(parts)}")
        return self._table(dict(enumerate(parts)))

    def sampled(self, shared: SharedParts, index: Tensor, per_row: RowParts | None = None) -> Tensor:
        """``(R, out_dim)`` the layer on R rows (samples) that share some parts and differ in others.

        The ``shared`` parts ``{i: (x_i, index_i)}`` and the bias are summed once per row of a table, as
        in :meth:`gathered` (``index_i`` ``None``: ``x_i``'s rows are the table's); every sample takes
        its table row by ``index`` (R,), and each ``per_row`` part ``{i: x_i}`` (``x_i`` of R rows) is
        added into the looked-up rows by an in-place matrix product. Every part must be given once.

        Why: S samples of a target share h_motion, a route's context or a goal and differ
        only in the latent z, so the sum over parts is made per shared row, and the ``(R × out_dim)``
        tensor is written once, not once per part and per sum.
        """
        per_row = self.check_parts(shared, per_row)
        out = self._table(shared).index_select(0, index.reshape(-1))
        return self.add_per_row(out, per_row)

    def check_parts(self, shared: SharedParts, per_row: RowParts | None) -> dict[int, Tensor]:
        """``per_row`` as a dict, after checking that every part is given once and each per-row part has
        this layer's width for it."""
        per_row = dict(per_row or {})
        given = sorted([*shared, *per_row])
        if given != list(range(len(self.in_dims))):
            raise ValueError(f"{self!r} takes parts {list(range(len(self.in_dims)))} once each, got {given}")
        for i, x in per_row.items():
            if x.shape[-1] != self.in_dims[i]:
                raise ValueError(f"{self!r}: part {i} has {x.shape[-1]} features, expected {self.in_dims[i]}")
        return per_row

    def add_per_row(self, out: Tensor, per_row: RowParts) -> Tensor:
        """``out`` (rows looked up from the table) with each per-row part's projection added in place."""
        for i, x in per_row.items():
            out.addmm_(x.reshape(out.shape[0], self.in_dims[i]), self.weight_of(i).T)
        return out

    def _table(self, parts: SharedParts) -> Tensor:
        """Bias plus the ``parts`` projected where they live and gathered, accumulated in place into the
        first of them (one ``(rows × out_dim)`` tensor, not one per part and per sum), in the order of
        the parts' indices: ``bias + x_0 + x_1 + …``, the digits of the broadcast sum."""
        out: Tensor | None = None
        for i, (x, index) in sorted(parts.items()):
            part = self.project(i, x)
            if index is not None:
                part = part.index_select(0, index)
            out = part.add_(self.linear.bias) if out is None else out.add_(part)
        if out is None:
            raise ValueError(f"{self!r}: a table needs at least one part")
        return out

    def forward(self, *parts: Tensor) -> Tensor:
        if len(parts) != len(self.in_dims):
            raise ValueError(f"{self!r} takes {len(self.in_dims)} inputs, got {len(parts)}")
        out = self.linear.bias
        for i, part in enumerate(parts):
            out = out + self.project(i, part)
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}({'+'.join(map(str, self.in_dims))}, {self.linear.out_features})"


#: rows per chunk of :meth:`ConcatMLP.sampled` without autograd: a (2,048 × 128) float32 buffer is 1 MiB
SAMPLED_CHUNK = 2048


class ConcatMLP(nn.Module):
    """MLP on concatenated inputs, LeakyReLU between layers, none after the last.

    ``head`` is a :class:`ConcatLinear`; callers that precompute its parts finish with :meth:`tail_from`.

    Shapes:
        - **input:** parts ``(*, d_i)``
        - **output:** ``(*, dims[-1])``
    """

    def __init__(self, in_dims: Sequence[int], dims: Sequence[int]) -> None:
        super().__init__()
        self.head = ConcatLinear(in_dims, dims[0])
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            layers += [nn.LeakyReLU(), nn.Linear(a, b)]
        self.tail = nn.Sequential(*layers)

    def tail_from(self, pre: Tensor, *, overwrite: bool = False) -> Tensor:
        """The rest of the MLP from the head's pre-activation (sum of projected parts plus bias).

        With ``overwrite`` the first activation is applied in place, so ``pre`` (which the caller must not
        use again) is not copied: for the decoders' ``(B·S × 128)`` pre-activations.
        """
        layers = list(self.tail)
        if overwrite and layers and isinstance(layers[0], nn.LeakyReLU):
            pre = F.leaky_relu_(pre, layers.pop(0).negative_slope)
        for layer in layers:
            pre = layer(pre)
        return pre

    def sampled(self, shared: SharedParts, index: Tensor, per_row: RowParts | None = None) -> Tensor:
        """``(R, dims[-1])`` the MLP on R samples that share some parts and differ in others: the head's
        :meth:`ConcatLinear.sampled`, then :meth:`tail_from` in place.

        Without autograd (validation, evaluation) the samples go through in equal chunks of at least
        :data:`SAMPLED_CHUNK` rows, the first layer's rows written into one reused buffer: it saves the
        one ``(R × 128)`` pre-activation (16 MB of fresh pages for 32 targets × 1,000 samples) that every
        batch wrote and read back. Each row's arithmetic is the same; the bits are too wherever the
        BLAS picks its kernel independently of the number of rows (on this machine: for 12 rows or more).
        """
        head = self.head
        if torch.is_grad_enabled():
            return self.tail_from(head.sampled(shared, index, per_row), overwrite=True)
        per_row = head.check_parts(shared, per_row)
        table, index = head._table(shared), index.reshape(-1)
        rows = index.shape[0]
        per_row = {i: x.reshape(rows, head.in_dims[i]) for i, x in per_row.items()}
        width = self.tail[-1].out_features if len(self.tail) else head.linear.out_features
        out = table.new_empty(rows, width)
        # equal chunks of SAMPLED_CHUNK rows or more: no chunk small enough for a BLAS's small-matrix path
        chunks = max(1, rows // SAMPLED_CHUNK)
        bounds = [rows * i // chunks for i in range(chunks + 1)]  # integers: exact at any size
        buffer = table.new_empty(max(b - a for a, b in itertools.pairwise(bounds)), table.shape[1])
        for start, stop in itertools.pairwise(bounds):
            pre = torch.index_select(table, 0, index[start:stop], out=buffer[: stop - start])
            pre = head.add_per_row(pre, {i: x[start:stop] for i, x in per_row.items()})
            out[start:stop] = self.tail_from(pre, overwrite=True)
        return out

    def forward(self, *parts: Tensor) -> Tensor:
        return self.tail_from(self.head(*parts))


def scaled_dot_attention(q: Tensor, k: Tensor, v: Tensor, mask: Tensor) -> Tensor:
    """Scaled dot-product attention with a boolean key mask; a query with no valid key gets zeros.

    Shapes:
        - **q:** ``(*, Lq, d)``, **k:** ``(*, Lk, d)``, **v:** ``(*, Lk, dv)``
        - **mask:** broadcastable to ``(*, Lq, Lk)``, True where the key may be attended
        - **output:** ``(*, Lq, dv)``
    """
    scores = (q @ k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
    weights = masked_softmax(scores, mask.expand_as(scores))
    return weights @ v.masked_fill(~mask.expand_as(scores).any(-2).unsqueeze(-1), 0.0)


class AttentionPool(nn.Module):
    """Multi-head attention of one query per row over a masked set of keys (Vaswani et al., 2017).

    Used for the decoders' context vector C: the query projects h_motion, keys and values project node
    encodings (all nodes of the graph, or the nodes along one traversal). A row with no valid key gets
    C = 0. Heads are small (128 / 32 = 4 dims), so scores are formed elementwise rather than with
    thousands of tiny matrix products.

    Args:
        query_dim: size of the query input (h_motion, 32).
        key_dim: size of the key/value inputs (node encodings, 32).
        embed_dim: size of C (128 in PGP).
        num_heads: parallel heads (32 in PGP), each of size ``embed_dim // num_heads``.

    Shapes:
        - **query:** ``(R, query_dim)``, **keys:** ``(R, M, key_dim)``, **mask:** ``(R, M)`` bool
        - **output:** ``(R, embed_dim)``
    """

    def __init__(self, query_dim: int, key_dim: int, embed_dim: int = 128, num_heads: int = 32) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(
                f"AttentionPool: embed_dim {embed_dim} is not divisible by num_heads {num_heads}"
            )
        self.embed_dim, self.num_heads = embed_dim, num_heads
        self.head_dim = embed_dim // num_heads
        self.q_proj = nn.Linear(query_dim, embed_dim)
        self.k_proj = nn.Linear(key_dim, embed_dim)
        self.v_proj = nn.Linear(key_dim, embed_dim)
        self.out_proj = nn.Linear(embed_dim, embed_dim)

    def _heads(self, x: Tensor) -> Tensor:
        return x.view(*x.shape[:-1], self.num_heads, self.head_dim)

    def _finish(self, weights: Tensor, values: Tensor, mask: Tensor, extra: Tensor | None = None) -> Tensor:
        """``weights`` (R, M, h) × ``values`` (R, M, h, d) (+ ``extra`` (R, h, d)) → output projection;
        zero for rows without a valid key."""
        ctx = (weights.unsqueeze(-1) * values).sum(1)
        if extra is not None:
            ctx = ctx + extra
        return self.out_proj(ctx.flatten(1)) * mask.any(-1, keepdim=True)

    def forward(self, query: Tensor, keys: Tensor, mask: Tensor) -> Tensor:
        q = self._heads(self.q_proj(query)).unsqueeze(1)  # (R, 1, h, d)
        scores = (self._heads(self.k_proj(keys)) * q).sum(-1) / math.sqrt(self.head_dim)  # (R, M, h)
        weights = masked_softmax(scores, mask.unsqueeze(-1).expand_as(scores), dim=1)
        return self._finish(weights, self._heads(self.v_proj(keys)), mask)

    def along_paths(
        self, query: Tensor, nodes: Tensor, paths: Tensor, owner: Tensor, positions: Tensor | None = None
    ) -> Tensor:
        """Attention of each path's owner's query over the nodes along the path.

        Keys and values are ``W(h_node + p_t)``, ``p_t`` an optional code for the position along the path.
        The query depends only on the batch element, so a score ``s = q·W_k (h_n + p_t)`` and a value
        ``W_v (h_n + p_t)`` belong to an (owner, node, position) triple, not to a path: they are computed
        once for each triple some path uses, as the rows ``[e·v, e]`` of a table with ``e = exp(s − m)``
        (``m`` the largest score of the owner, per head). Every path's context is then one sum of its
        rows, ``Σ e·v / Σ e`` per head (``F.embedding_bag``), the softmax-weighted mean of its values.
        No ``(paths × positions × embed_dim)`` tensor is materialised, and the gradient is autograd's.

        A path whose scores all lie far below its owner's largest (~70 in float32) would lose its weights
        to underflow; such rows (none in practice) are recomputed exactly by :meth:`along_paths_gathered`.

        :param query: ``(B, query_dim)``; :param nodes: ``(B, N, key_dim)``.
        :param paths: ``(P, H)`` node indices within the owner's graph, −1 for none.
        :param owner: ``(P,)`` batch element of each path. :param positions: ``(H, key_dim)`` or ``None``.
        :returns: ``(P, embed_dim)``; zero for a path without nodes.
        """
        b, n, _ = nodes.shape
        p, h = paths.shape
        heads, dim = self.num_heads, self.head_dim
        mask = paths >= 0
        q = self._heads(self.q_proj(query))  # (B, heads, d)
        scale = 1.0 / math.sqrt(dim)
        node_scores = (self._heads(self.k_proj(nodes)) * q.unsqueeze(1)).sum(-1) * scale  # (B, N, heads)
        node_values = self._heads(self.v_proj(nodes)).reshape(b * n, heads, dim)
        # the (owner, node, position) triples the paths use, as flat ids, each once
        t = torch.arange(h, device=paths.device)
        triple = ((owner[:, None] * n + paths) * h + t)[mask]  # path by path, in position order
        used = torch.zeros(b * n * h, dtype=torch.bool, device=paths.device)
        used[triple] = True
        ids = used.nonzero().squeeze(-1)  # (U,)
        row_of = used.long().cumsum(0) - 1
        flat_node, pos = ids // h, ids % h
        own = flat_node // n
        scores = node_scores.reshape(b * n, heads).index_select(0, flat_node)  # (U, heads)
        values = node_values.index_select(0, flat_node)  # (U, heads, d)
        if positions is not None:
            pos_keys = self._heads(positions[:h] @ self.k_proj.weight.T)  # (H, heads, d)
            pos_scores = torch.einsum("thd,bhd->bth", pos_keys, q) * scale  # (B, H, heads)
            scores = scores + pos_scores.reshape(b * h, heads).index_select(0, own * h + pos)
            values = values + self._heads(positions[:h] @ self.v_proj.weight.T).index_select(0, pos)
        peak = scores.new_full((b, heads), -math.inf).scatter_reduce_(
            0, own[:, None].expand(-1, heads), scores.detach(), "amax"
        )
        weights = torch.exp(scores - peak.index_select(0, own))  # (U, heads), in (0, 1]
        table = torch.cat([(weights.unsqueeze(-1) * values).flatten(1), weights], 1)  # (U, heads·(d + 1))
        counts = mask.sum(-1)
        sums = F.embedding_bag(row_of[triple], table, counts.cumsum(0) - counts, mode="sum")
        total = sums[:, heads * dim :]  # (P, heads): Σ e
        tiny = _tiny_total(total.dtype)
        ctx = sums[:, : heads * dim].view(p, heads, dim) / total.clamp_min(tiny).unsqueeze(-1)
        out = self.out_proj(ctx.flatten(1))
        has_node = mask.any(-1)
        lost = (total < tiny).any(-1) & has_node
        if bool(lost.any()):  # underflow: recompute those paths exactly
            rows = lost.nonzero().squeeze(-1)
            exact = self.along_paths_gathered(query, nodes, paths[rows], owner[rows], positions)
            out = out.index_put((rows,), exact)
        return out * has_node.unsqueeze(-1)

    def along_paths_gathered(
        self, query: Tensor, nodes: Tensor, paths: Tensor, owner: Tensor, positions: Tensor | None = None
    ) -> Tensor:
        """:meth:`along_paths` the straightforward way: each path's node encodings (+ position code)
        copied out, then plain attention. Exact for any scores, at ``P × H × key_dim`` memory; the
        reference the fast form is tested against."""
        keys = nodes[owner[:, None], paths.clamp_min(0)]
        if positions is not None:
            keys = keys + positions[: paths.shape[1]]
        return self(query[owner], keys, paths >= 0)

    def extra_repr(self) -> str:
        return f"embed_dim={self.embed_dim}, num_heads={self.num_heads}"


def _tiny_total(dtype: torch.dtype) -> float:
    """A softmax denominator below this has lost precision to underflow: the smallest normal number over
    the machine epsilon (~1e-31 in float32, a path whose largest weight is e^-71 of its owner's; 0.06 in
    float16, whose exponent range is small)."""
    info = torch.finfo(dtype)
    return info.tiny / info.eps
