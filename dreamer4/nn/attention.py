"""Attention for the block-causal space/time transformer: token layouts, masks, KV cache.

Dimension letters (this file and `transformer.py`): B batch, T frames in this call, S tokens
per frame, D width, H query heads, G = H / Hkv query heads per KV head, hd head size,
n frames held by the cache, P = hd / 2 rotary pairs.

- `TokenLayout` names the groups that make up the S tokens of a frame and which group may
  attend to which (query group → key groups). The same rule holds within a frame and across
  frames: a query at frame t sees keys at frames t' with t − C < t' ≤ t, and only in groups its
  group may attend. Nothing but the agent group attends to an isolated agent group simply by
  no other group listing it.
- `attention_mask` turns a layout into the boolean mask of one layer kind (`space`: within
  the frame; `time`: same slot across frames; `dense`: all slots across frames), or None when
  nothing is masked (so SDPA takes its unmasked fast path). The transformer caches them.
- `Attention`: fused QKV projection, GQA (`kv_heads` divides `heads`; K/V are never repeated:
  SDPA gets `enable_gqa=True`, the soft-cap path folds the G query heads into rows of one
  matmul), QK-norm (RMSNorm over hd), RoPE, attention-logit soft capping.
- Soft capping `cap · tanh(logits / cap)` cannot run inside SDPA, so with `softcap` set the
  attention is explicit math: the (L, M) logits are materialised, capped, masked and
  softmaxed in four passes (under bf16 autocast in bf16, like the matmul that makes them).
  Cost is measured in docs/transformer.md.
- `KVCache` streams frames: per temporal layer it keeps post-norm, post-RoPE K/V of the last
  C − 1 frames in a preallocated buffer laid out for that layer's attention, so a pass for a new
  frame writes its K/V into a scratch slot and attends to a view — no copy of the past per
  pass. `write=False` passes leave the stored frames untouched; a `write=True` pass commits
  them and slides the window. Space-only layers keep nothing.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .norms import RMSNorm
from .rope import apply_rope

KINDS = ("space", "time", "dense")


# --------------------------------------------------------------------------- token layout


@dataclass(frozen=True)
class Group:
    """`size` consecutive tokens of a frame; `grid=(rows, cols)` gives them row-major 2D positions."""

    name: str
    size: int
    grid: tuple[int, int] | None = None

    def __post_init__(self):
        if not isinstance(self.size, int) or self.size < 1:
            raise ValueError(f"group {self.name!r}: size={self.size!r} must be a positive int")
        if self.grid is not None:
            rows, cols = self.grid
            if rows * cols != self.size:
                raise ValueError(f"group {self.name!r}: grid={self.grid} does not hold size={self.size} tokens")


class TokenLayout:
    """The S tokens of one frame: ordered groups plus the query→key attend rule between groups.

    groups: `Group`s or tuples `(name, size)` / `(name, size, (rows, cols))`, in token order.
    attend: {query group: key groups it may attend}; every group must be listed and must attend
        to itself (a `time` layer lets a slot see only its own slot). None = all see all.
    """

    def __init__(self, groups: Sequence[Group | tuple], attend: Mapping[str, Iterable[str]] | None = None):
        self.groups = tuple(g if isinstance(g, Group) else Group(*g) for g in groups)
        names = [g.name for g in self.groups]
        if not names:
            raise ValueError("a TokenLayout needs at least one group")
        if len(set(names)) != len(names):
            raise ValueError(f"group names must be unique, got {names}")
        if attend is None:
            attend = {n: names for n in names}
        missing = [n for n in names if n not in attend]
        if missing:
            raise ValueError(f"attend has no entry for group(s) {missing}; groups: {names}")
        pairs = set()
        for query, keys in attend.items():
            keys = list(keys)
            for name in (query, *keys):
                if name not in names:
                    raise ValueError(f"attend names unknown group {name!r}; groups: {names}")
            if query not in keys:
                raise ValueError(f"group {query!r} must attend to itself (attend[{query!r}]={keys})")
            pairs.update((query, k) for k in keys)
        self.attend = frozenset(pairs)
        self._key = (self.groups, tuple(sorted(self.attend)))

    @classmethod
    def single(cls, size: int, grid: tuple[int, int] | None = None, name: str = "tokens") -> TokenLayout:
        """One group of `size` tokens that all attend to each other."""
        return cls([Group(name, size, grid)])

    @property
    def size(self) -> int:
        return sum(g.size for g in self.groups)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(g.name for g in self.groups)

    def slice(self, name: str) -> slice:
        """Token indices of group `name` within a frame (for `x[:, :, layout.slice('latents')]`)."""
        start = 0
        for g in self.groups:
            if g.name == name:
                return slice(start, start + g.size)
            start += g.size
        raise ValueError(f"unknown group {name!r}; groups: {list(self.names)}")

    @property
    def full(self) -> bool:
        """True when every group may attend to every group (no group mask)."""
        return len(self.attend) == len(self.groups) ** 2

    @property
    def has_grid(self) -> bool:
        return any(g.grid is not None for g in self.groups)

    def group_mask(self, device=None) -> torch.Tensor:
        """(S, S) bool: [query token, key token] may attend."""
        gid = torch.cat([torch.full((g.size,), i) for i, g in enumerate(self.groups)])
        allowed = torch.tensor(
            [[(q.name, k.name) in self.attend for k in self.groups] for q in self.groups], dtype=torch.bool)
        return allowed[gid[:, None], gid[None, :]].to(device)

    def grid_positions(self, device=None) -> torch.Tensor:
        """(S, 2) (row, col) per token; (0, 0) for tokens of groups without a grid."""
        parts = []
        for g in self.groups:
            if g.grid is None:
                parts.append(torch.zeros(g.size, 2, dtype=torch.long))
            else:
                rows, cols = g.grid
                r, c = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
                parts.append(torch.stack((r.flatten(), c.flatten()), dim=1))
        return torch.cat(parts).to(device)

    def __eq__(self, other):
        return isinstance(other, TokenLayout) and self._key == other._key

    def __hash__(self):
        return hash(self._key)

    def __repr__(self):
        groups = ", ".join(f"{g.name}:{g.size}" + (f"@{g.grid[0]}x{g.grid[1]}" if g.grid else "") for g in self.groups)
        rules = {q.name: [k.name for k in self.groups if (q.name, k.name) in self.attend] for q in self.groups}
        return f"TokenLayout({groups}; attend={rules})"


def attention_mask(
    kind: str, layout: TokenLayout, frames: int, past: int, context: int, device=None
) -> torch.Tensor | None:
    """Bool mask (True = may attend) of one layer kind, or None where nothing is masked.

    Queries are `frames` frames that follow `past` cached frames; keys are the past frames and
    the query frames. Shapes: space (S, S); time (frames, past + frames);
    dense (frames·S, (past + frames)·S), token order frame-major.
    """
    if kind == "space":
        return None if layout.full else layout.group_mask(device)
    qt = past + torch.arange(frames, device=device)[:, None]
    kt = torch.arange(past + frames, device=device)[None, :]
    in_window = (kt <= qt) & (kt > qt - context)  # (frames, past + frames)
    if kind == "time":
        return None if bool(in_window.all()) else in_window
    if kind == "dense":
        if layout.full and bool(in_window.all()):
            return None
        group = layout.group_mask(device)
        mask = in_window[:, None, :, None] & group[None, :, None, :]  # (Tq, S, Tk, S)
        return mask.reshape(frames * layout.size, (past + frames) * layout.size)
    raise ValueError(f"unknown layer kind {kind!r}; valid: {KINDS}")


# --------------------------------------------------------------------------- attention core


def attend(q, k, v, mask: torch.Tensor | None, softcap: float | None) -> torch.Tensor:
    """Softmax attention. q (N, H, L, hd), k/v (N, Hkv, M, hd), mask (L, M) bool or None.

    GQA: query head h uses KV head h // G (SDPA's `enable_gqa` convention).
    """
    if softcap is None:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=k.shape[1] != q.shape[1])
    N, H, L, hd = q.shape
    Hkv, M = k.shape[1], k.shape[2]
    G = H // Hkv
    # Fold the G query heads of a KV head into rows: one (G·L, hd) × (hd, M) matmul per KV head,
    # and fold 1/(sqrt(hd)·cap) into q (L·hd values, not L·M logits).
    qg = (q * (1.0 / (math.sqrt(hd) * softcap))).reshape(N, Hkv, G * L, hd)
    logits = torch.tanh(torch.matmul(qg, k.transpose(-1, -2))).view(N, Hkv, G, L, M)
    if mask is None:
        logits = logits * softcap
    else:  # cap and mask in one pass: bias + cap · tanh(.), bias = 0 / -inf
        bias = torch.zeros(mask.shape, dtype=logits.dtype, device=mask.device).masked_fill_(~mask, float("-inf"))
        logits = torch.add(bias, logits, alpha=softcap)
    # Under bf16 autocast the logits stay bf16 (as the matmul returns them); CPU and CUDA softmax
    # kernels accumulate bf16 in fp32.
    probs = logits.softmax(dim=-1).view(N, Hkv, G * L, M)
    return torch.matmul(probs, v).view(N, H, L, hd)


class Attention(nn.Module):
    """Multi-head attention of one layer kind over (B, T, S, D) tokens."""

    def __init__(self, width: int, heads: int, kv_heads: int, qk_norm: bool, softcap: float | None, kind: str):
        super().__init__()
        if kind not in KINDS:
            raise ValueError(f"unknown layer kind {kind!r}; valid: {KINDS}")
        self.heads, self.kv_heads, self.head_dim = heads, kv_heads, width // heads
        self.softcap, self.kind = softcap, kind
        self.qkv = nn.Linear(width, (heads + 2 * kv_heads) * self.head_dim, bias=False)
        self.out = nn.Linear(heads * self.head_dim, width, bias=False)
        self.q_norm = RMSNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = RMSNorm(self.head_dim) if qk_norm else nn.Identity()

    def forward(self, x, rope: tuple[torch.Tensor, torch.Tensor] | None, mask, cache: KVCache | None = None,
                layer: int | None = None) -> torch.Tensor:
        """x (B, T, S, D); rope: cos/sin (T or 1, S, P) or None; mask from `attention_mask`."""
        B, T, S, _ = x.shape
        H, Hkv, hd = self.heads, self.kv_heads, self.head_dim
        q, k, v = self.qkv(x).split((H * hd, Hkv * hd, Hkv * hd), dim=-1)
        dtype = q.dtype  # bf16 under autocast: QK-norm and RoPE run in fp32, one cast back
        q = self.q_norm(q.reshape(B, T, S, H, hd).float())
        k = self.k_norm(k.reshape(B, T, S, Hkv, hd).float())
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        q, k, v = q.to(dtype), k.to(dtype), v.reshape(B, T, S, Hkv, hd)
        if self.kind == "space":  # (B·T, H, S, hd): attention within each frame
            o = attend(q.reshape(B * T, S, H, hd).transpose(1, 2), k.reshape(B * T, S, Hkv, hd).transpose(1, 2),
                       v.reshape(B * T, S, Hkv, hd).transpose(1, 2), mask, self.softcap)
            o = o.transpose(1, 2).reshape(B, T, S, H * hd)
        elif self.kind == "time":  # (B·S, H, T, hd): each slot along its own frames
            q = q.permute(0, 2, 3, 1, 4).reshape(B * S, H, T, hd)
            if cache is None:
                k = k.permute(0, 2, 3, 1, 4).reshape(B * S, Hkv, T, hd)
                v = v.permute(0, 2, 3, 1, 4).reshape(B * S, Hkv, T, hd)
            else:
                k, v = cache.extend(layer, self.kind, k, v)
            o = attend(q, k, v, mask, self.softcap)
            o = o.reshape(B, S, H, T, hd).permute(0, 3, 1, 2, 4).reshape(B, T, S, H * hd)
        else:  # dense, (B, H, T·S, hd): all tokens of the frames in the window (views, no copy)
            q = q.reshape(B, T * S, H, hd).transpose(1, 2)
            if cache is None:
                k = k.reshape(B, T * S, Hkv, hd).transpose(1, 2)
                v = v.reshape(B, T * S, Hkv, hd).transpose(1, 2)
            else:
                k, v = cache.extend(layer, self.kind, k, v)
            o = attend(q, k, v, mask, self.softcap)
            o = o.transpose(1, 2).reshape(B, T, S, H * hd)
        return self.out(o)


# --------------------------------------------------------------------------- KV cache


class KVCache:
    """K/V of the last `context − 1` frames for each temporal layer; made by `Transformer.init_cache`.

    `frames`: frames held (≤ C − 1); `pos`: absolute index of the next frame (its time position).
    Buffers are allocated on first use (dtype/device of the first K/V) and laid out per kind:
    dense (B, Hkv, cap, S, hd), time (B, S, Hkv, cap, hd), so a prefix along `cap` is a view.
    Inference only: the buffers are written in place.
    """

    def __init__(self, batch_size: int, context: int, layers: Sequence[int]):
        self.batch_size, self.context, self.layers = batch_size, context, tuple(layers)
        self.frames = 0
        self.pos = 0
        self.layout: TokenLayout | None = None
        self._k: dict[int, torch.Tensor] = {}
        self._v: dict[int, torch.Tensor] = {}
        self._kind: dict[int, str] = {}
        self._pending = 0  # frames of the current pass, written into scratch slots
        self.last_input = None  # for models that read the last written frame's inputs (a tuple; reset clears)

    def __repr__(self):
        return f"KVCache(batch={self.batch_size}, frames={self.frames}, pos={self.pos}, layers={self.layers})"

    def reset(self) -> None:
        """Forget all frames (keeps the buffers)."""
        self.frames = self.pos = 0
        self.last_input = None

    def begin(self, batch: int, frames: int, layout: TokenLayout) -> None:
        """Called by the transformer before a pass over `frames` new frames."""
        if batch != self.batch_size:
            raise ValueError(f"cache was made for batch_size={self.batch_size}, got a batch of {batch}")
        if self.layout is None:
            self.layout = layout
        elif layout != self.layout:
            raise ValueError(f"cache holds frames of layout {self.layout}, got {layout}")
        self._pending = frames

    def _time_dim(self, kind: str) -> int:
        return 2 if kind == "dense" else 3

    def extend(self, layer: int, kind: str, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Put the new frames' K/V (B, T, S, Hkv, hd) after the stored ones; return both, as the
        attention of `kind` wants them: dense (B, Hkv, (n+T)·S, hd), time (B·S, Hkv, n+T, hd)."""
        B, T, S, Hkv, hd = k.shape
        n, dim = self.frames, self._time_dim(kind)
        self._kind[layer] = kind
        order = (0, 3, 1, 2, 4) if kind == "dense" else (0, 2, 3, 1, 4)  # to the buffer layout
        out = []
        for store, new in ((self._k, k), (self._v, v)):
            buf = store.get(layer)
            if buf is not None and buf.dtype != new.dtype:
                raise ValueError(f"cache holds {buf.dtype} K/V but this pass makes {new.dtype}: "
                                 "stream a cache under one precision (autocast on or off throughout)")
            if buf is None or buf.shape[dim] < n + T:
                shape = list(new.permute(order).shape)
                shape[dim] = max(self.context - 1, n + T)
                grown = new.new_empty(shape)
                if buf is not None:
                    grown.narrow(dim, 0, n).copy_(buf.narrow(dim, 0, n))
                store[layer] = buf = grown
            buf.narrow(dim, n, T).copy_(new.permute(order))
            view = buf.narrow(dim, 0, n + T)
            if kind == "dense":
                out.append(view.reshape(B, Hkv, (n + T) * S, hd))
            else:
                out.append(view.reshape(B * S, Hkv, n + T, hd))
        return out[0], out[1]

    def commit(self) -> None:
        """Keep the frames of the pass just run: slide the window to the last C − 1 frames."""
        total, keep = self.frames + self._pending, self.context - 1
        if total > keep:
            for layer, kind in self._kind.items():
                dim = self._time_dim(kind)
                for store in (self._k, self._v):
                    buf = store[layer]
                    buf.narrow(dim, 0, keep).copy_(buf.narrow(dim, total - keep, keep).clone())
        self.frames = min(total, keep)
        self.pos += self._pending
        self._pending = 0

    def stored(self, layer: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The held K/V of `layer` (views in its buffer layout), or None before the first write."""
        if layer not in self._k or self.frames == 0:
            return None
        dim = self._time_dim(self._kind[layer])
        return self._k[layer].narrow(dim, 0, self.frames), self._v[layer].narrow(dim, 0, self.frames)
