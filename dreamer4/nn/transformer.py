"""The efficient block-causal space/time transformer (paper §3.4), shared by tokenizer and dynamics.

Tokens are (B, T, S, D): T frames of S tokens, the S tokens described by a `TokenLayout`
(named groups + who may attend to whom). Every layer is pre-norm:
`x += Attn(RMSNorm(x)); x += SwiGLU(RMSNorm(x))`, and a final RMSNorm normalizes the output.

Layer kinds (`layer_kinds`), from the config:
- `temporal_every=1, temporal_mode='dense'`: every layer is `dense` — block-causal attention
  over all tokens of the current and the past frames inside the sliding window of C frames.
- `temporal_every=n>1`: layer i is temporal iff (i + 1) % n == 0, i.e. the *last* layer of
  each group of n (as in Llama 4's interleaving: spatial layers first build the frame's
  features, then one layer reads the past). The others are `space` (within the frame only).
  `temporal_mode` picks the temporal kind: `dense`, or `time` (each token slot attends to the
  same slot in the current and past frames; group rules still apply, and a group always sees
  itself, so in practice a time layer is unmasked apart from causality and the window).
  We require depth ≥ temporal_every (otherwise no layer would look at the past) and
  temporal_every ≥ 2 for `time` (otherwise no layer would mix tokens within a frame).

Each kind runs SDPA on its own reshape: space (B·T, S), time (B·S, T), dense (B, T·S). Masks
are built once per (kind, layout, frames, cached frames, device) and reused. Time positions for
RoPE are absolute frame indices (0 for the first frame of a full pass, `cache.pos` when
streaming), grid positions come from the layout (see `rope.py`).

Streaming with the KV cache (see docs/transformer.md):

    cache = model.init_cache(batch_size)
    for t in range(steps):
        for _ in range(K):                                     # e.g. denoising passes
            y = model(x_t, layout, cache=cache)                # (B, 1, S, D); cache unchanged
        model(x_t_final, layout, cache=cache, write=True)      # append frame t's K/V once

`write=True` also returns the outputs, so a pass can both compute and commit a frame. Only
temporal layers keep K/V, and only for the last C − 1 frames, which is all a later frame can see.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import torch
from torch import nn

from .attention import Attention, KVCache, TokenLayout, attention_mask
from .norms import RMSNorm, SwiGLU
from .rope import rope_cos_sin, rope_frequencies, rope_sections


def layer_kinds(depth: int, temporal_every: int, temporal_mode: str) -> tuple[str, ...]:
    """Kind of each layer: 'space', or the temporal kind (`temporal_mode`) every n-th layer."""
    return tuple(temporal_mode if (i + 1) % temporal_every == 0 else "space" for i in range(depth))


class Block(nn.Module):
    def __init__(self, width, heads, kv_heads, mlp_ratio, qk_norm, softcap, dropout, kind):
        super().__init__()
        self.kind = kind
        self.norm1 = RMSNorm(width)
        self.attn = Attention(width, heads, kv_heads, qk_norm, softcap, kind)
        self.norm2 = RMSNorm(width)
        self.mlp = SwiGLU(width, mlp_ratio)
        self.drop = nn.Dropout(dropout)  # residual dropout on both branches

    def forward(self, x, rope, mask, cache=None, layer=None):
        x = x + self.drop(self.attn(self.norm1(x), rope, mask, cache, layer))
        return x + self.drop(self.mlp(self.norm2(x)))


class Transformer(nn.Module):
    """Block-causal space/time transformer on (B, T, S, D) tokens. Arguments = `TransformerConfig`."""

    def __init__(
        self,
        width: int,
        depth: int,
        heads: int,
        kv_heads: int,
        mlp_ratio: float = 4.0,
        qk_norm: bool = True,
        softcap: float | None = None,
        temporal_every: int = 1,
        temporal_mode: Literal["dense", "time"] = "dense",
        context: int = 16,
        dropout: float = 0.0,
        rope_base: float = 10000.0,
    ):
        super().__init__()
        for name, value in (("width", width), ("depth", depth), ("heads", heads), ("kv_heads", kv_heads),
                            ("temporal_every", temporal_every), ("context", context)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} must be a positive int")
        if width % heads:
            raise ValueError(f"heads={heads} must divide width={width}")
        if heads % kv_heads:
            raise ValueError(f"kv_heads={kv_heads} must divide heads={heads}")
        if temporal_mode not in ("dense", "time"):
            raise ValueError(f"temporal_mode={temporal_mode!r} must be 'dense' or 'time'")
        if temporal_every > depth:
            raise ValueError(f"temporal_every={temporal_every} > depth={depth}: no layer would attend over time")
        if temporal_mode == "time" and temporal_every < 2:
            raise ValueError("temporal_mode='time' needs temporal_every >= 2: with temporal_every=1 "
                             "no layer would mix the tokens of a frame")
        if softcap is not None and not softcap > 0:
            raise ValueError(f"softcap={softcap!r} must be positive or None")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout={dropout!r} must lie in [0, 1)")
        self.width, self.depth, self.heads, self.kv_heads = width, depth, heads, kv_heads
        self.head_dim = width // heads
        self.mlp_ratio, self.softcap, self.context, self.rope_base = mlp_ratio, softcap, context, rope_base
        self.temporal_every, self.temporal_mode = temporal_every, temporal_mode
        self.kinds = layer_kinds(depth, temporal_every, temporal_mode)
        self.temporal_layers = tuple(i for i, k in enumerate(self.kinds) if k != "space")
        # Plain attributes (not buffers): float64 tables must not follow `model.to(bfloat16)`.
        self._freqs = {k: rope_frequencies(rope_sections(self.head_dim, k), rope_base) for k in set(self.kinds)}
        self._memo: dict = {}  # masks and static RoPE tables, per shape/layout/device
        self.blocks = nn.ModuleList(
            Block(width, heads, kv_heads, mlp_ratio, qk_norm, softcap, dropout, kind) for kind in self.kinds)
        self.norm = RMSNorm(width)
        self._init_weights()

    @classmethod
    def from_config(cls, cfg) -> Transformer:
        """Build from a `dreamer4.config.TransformerConfig` (field names = constructor arguments)."""
        return cls(**dataclasses.asdict(cfg))

    def _init_weights(self):
        # GPT-2 / nanoGPT: N(0, 0.02), residual output projections scaled by 1/sqrt(2·depth).
        for name, p in self.named_parameters():
            if p.dim() == 2:
                std = 0.02 / math.sqrt(2 * self.depth) if name.endswith(("attn.out.weight", "mlp.w2.weight")) else 0.02
                nn.init.normal_(p, std=std)

    # ----------------------------------------------------------------------- forward

    def forward(self, x: torch.Tensor, layout: TokenLayout | None = None, cache: KVCache | None = None,
                write: bool = False) -> torch.Tensor:
        """x (B, T, S, D) → (B, T, S, D).

        layout: the S tokens' groups, attend rules and grid positions; None = one group, all
            tokens attend to each other, no grid positions.
        cache: stream these T frames after the cached ones (T is usually 1). Outputs equal
            those of a full pass over the whole sequence with the same sliding window.
        write: append these frames' K/V to `cache` after the pass (else it is left unchanged).
        """
        if x.dim() != 4 or x.shape[-1] != self.width:
            raise ValueError(f"x must have shape (B, T, S, D={self.width}), got {tuple(x.shape)}")
        B, T, S, _ = x.shape
        layout = TokenLayout.single(S) if layout is None else layout
        if layout.size != S:
            raise ValueError(f"x has S={S} tokens per frame but the layout has {layout.size}: {layout}")
        if write and cache is None:
            raise ValueError("write=True needs a cache (model.init_cache(batch_size))")
        past, start = 0, 0
        if cache is not None:
            if torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in self.parameters())):
                raise RuntimeError("the KV cache is for inference (it is written in place): "
                                   "run under torch.no_grad() or torch.inference_mode()")
            if cache.context != self.context or cache.layers != self.temporal_layers:
                raise ValueError(f"{cache} was not made by this model (model.init_cache)")
            cache.begin(B, T, layout)
            past, start = cache.frames, cache.pos
        times = torch.arange(start, start + T, device=x.device)
        ctx = {kind: (self._rope(kind, layout, times), self._mask(kind, layout, T, past, x.device))
               for kind in set(self.kinds)}
        for i, block in enumerate(self.blocks):
            x = block(x, *ctx[block.kind], cache, i)
        if write:
            cache.commit()
        return self.norm(x)

    def _mask(self, kind, layout, frames, past, device):
        key = ("mask", kind, layout, frames, past, str(device))
        if key not in self._memo:
            if len(self._memo) > 256:  # many distinct shapes: start over rather than grow forever
                self._memo.clear()
            self._memo[key] = attention_mask(kind, layout, frames, past, self.context, device)
        return self._memo[key]

    def _rope(self, kind, layout, times):
        device = times.device
        key = ("freqs", kind, layout, str(device))
        if key not in self._memo:  # frequencies and grid positions: static per layout and device
            self._memo[key] = (self._freqs[kind].to(device), layout.grid_positions(device))
        freqs, grid = self._memo[key]
        if kind == "space":  # positions within the frame only: the table is static too
            if not layout.has_grid:
                return None
            key = ("rope", kind, layout, str(device))
            if key not in self._memo:
                self._memo[key] = rope_cos_sin(times[:1] * 0, grid, freqs)
            return self._memo[key]
        return rope_cos_sin(times, grid, freqs)

    # ----------------------------------------------------------------------- cache

    def init_cache(self, batch_size: int) -> KVCache:
        """An empty KV cache for streaming `batch_size` sequences frame by frame."""
        return KVCache(batch_size, self.context, self.temporal_layers)

    # ----------------------------------------------------------------------- size

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def flops_per_token(self, tokens_per_frame: int, frames: int | None = None) -> float:
        """Forward FLOPs per token (multiply-add = 2 FLOPs); training ≈ 3× this.

        Counts the matmuls and the attention (QKᵀ and PV) over every key in the causal window,
        as SDPA computes them (group masks do not reduce the count). `frames`: sequence length
        of a full pass (average window over its frames); None = streaming steady state (the
        new frame sees a full window of C frames).
        """
        S, D, hd, H, Hkv = tokens_per_frame, self.width, self.head_dim, self.heads, self.kv_heads
        hidden = self.blocks[0].mlp.hidden
        matmul = D * (H + 2 * Hkv) * hd + H * hd * D + 3 * D * hidden
        if frames is None:
            window = float(self.context)
        else:
            window = sum(min(t + 1, self.context) for t in range(frames)) / frames
        keys = {"space": S, "time": window, "dense": window * S}
        attention = sum(4 * H * hd * keys[kind] for kind in self.kinds)
        return 2.0 * matmul * self.depth + attention
