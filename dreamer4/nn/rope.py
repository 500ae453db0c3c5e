"""Rotary position embeddings over three axes: time (frame index), patch row, patch column.

Paper §3.4 uses RoPE in space and time without details; our resolution:

- A head of size hd has P = hd/2 rotary pairs (the "half" layout: pair i is (x[i], x[P+i])).
  The pairs are split between the axes according to what the layer kind attends over:
  `space` layers give all pairs to (row, col) (half each); `time` layers give all pairs to
  time; `dense` layers give half to time and a quarter each to row and col. Each axis's pairs
  use frequencies base^(-j/n), j < n, n = that axis's pair count (the usual 1D RoPE spectrum).
- Time positions are absolute frame indices, so K/V written to a cache stay valid after the
  window slides, and streaming past the context length C keeps counting (`KVCache.pos`).
- Grid positions come from the token layout (`TokenLayout`, groups with a `grid`). Tokens that
  carry no grid position (latents, registers, actions, …) get row = col = 0, i.e. no spatial
  rotation: the same as the patch at (0, 0). Attention only sees relative offsets, so that is
  just "a fixed place on the grid"; such tokens still get time rotation in dense layers.
- Queries and keys of the same token share one rotation, so two tokens of the same frame (time
  offset 0) or the same slot (grid offset 0) get no positional signal on that axis — which is
  why a `space` layer can drop the time axis and a `time` layer the grid axes.

Angles are built in float64 (frame indices grow without bound while streaming) and rotations
are applied in fp32, then cast back to the input dtype (bf16 under autocast).
"""

from __future__ import annotations

import torch

AXES = ("time", "row", "col")


def rope_sections(head_dim: int, kind: str) -> tuple[int, int, int]:
    """Rotary pairs given to (time, row, col) for a layer `kind` in {'space', 'time', 'dense'}."""
    if head_dim % 2 or head_dim < 8:
        raise ValueError(f"RoPE needs an even head_dim >= 8, got head_dim={head_dim}")
    pairs = head_dim // 2
    if kind == "space":
        row = pairs // 2
        return (0, row, pairs - row)
    if kind == "time":
        return (pairs, 0, 0)
    if kind == "dense":
        time = pairs // 2
        row = (pairs - time) // 2
        return (time, row, pairs - time - row)
    raise ValueError(f"unknown layer kind {kind!r}; valid: 'space', 'time', 'dense'")


def rope_frequencies(sections: tuple[int, int, int], base: float) -> torch.Tensor:
    """(3, P) float64 inverse frequencies; row a is zero outside axis a's section."""
    pairs = sum(sections)
    freqs = torch.zeros(len(AXES), pairs, dtype=torch.float64)
    start = 0
    for axis, n in enumerate(sections):
        if n:
            freqs[axis, start : start + n] = base ** (-torch.arange(n, dtype=torch.float64) / n)
        start += n
    return freqs


def rope_cos_sin(
    time_pos: torch.Tensor, grid_pos: torch.Tensor, freqs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin tables of shape (T, S, P) in fp32.

    time_pos: (T,) frame indices; grid_pos: (S, 2) (row, col) per token slot; freqs: (3, P).
    """
    t = time_pos.to(torch.float64)[:, None, None] * freqs[0]  # (T, 1, P)
    g = grid_pos.to(torch.float64)
    rc = g[:, 0, None] * freqs[1] + g[:, 1, None] * freqs[2]  # (S, P)
    angles = t + rc[None]  # (T, S, P)
    return angles.cos().float(), angles.sin().float()


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate x of shape (B, T, S, H, hd) with tables (T, S, hd/2), broadcast over B and H."""
    dtype = x.dtype
    x = x.float()
    cos, sin = cos[:, :, None, :], sin[:, :, None, :]
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((x1 * cos - x2 * sin, x2 * cos + x1 * sin), dim=-1).to(dtype)
