"""RMSNorm and the SwiGLU MLP (paper §3.4: pre-layer RMSNorm, SwiGLU).

- `RMSNorm` normalizes in fp32 and returns the input dtype, so it is safe under bf16 autocast
  (the mean of squares of bf16 values loses digits quickly). It is also the QK-norm.
- `SwiGLU` uses the LLaMA convention for its hidden width: `mlp_ratio` names the ratio of a
  classic two-matrix MLP, and the three-matrix SwiGLU gets 2/3 of that width (rounded up to a
  multiple of 8), so `mlp_ratio=4` costs the same parameters and FLOPs as a 4× GELU MLP.
  The gate and value matrices are fused into one `Linear` (one matmul instead of two).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class RMSNorm(nn.Module):
    """y = x / rms(x) · g over the last dimension, computed in fp32."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.rms_norm(x.float(), (x.shape[-1],), self.weight.float(), self.eps).to(x.dtype)


def swiglu_hidden(width: int, mlp_ratio: float) -> int:
    """Hidden width of the SwiGLU MLP: 2/3 · mlp_ratio · width, rounded up to a multiple of 8."""
    return 8 * math.ceil(2 / 3 * mlp_ratio * width / 8)


class SwiGLU(nn.Module):
    """out = W2 (silu(W1 x) ⊙ W3 x), with W1 and W3 fused into one matmul."""

    def __init__(self, width: int, mlp_ratio: float):
        super().__init__()
        self.hidden = swiglu_hidden(width, mlp_ratio)
        self.w13 = nn.Linear(width, 2 * self.hidden, bias=False)
        self.w2 = nn.Linear(self.hidden, width, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate, value = self.w13(x).chunk(2, dim=-1)
        return self.w2(F.silu(gate) * value)
