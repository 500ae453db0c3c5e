"""Neural-network building blocks: the efficient block-causal space/time transformer (paper §3.4).

Public API (see docs/transformer.md): `Transformer` (+ `from_config`, `init_cache`,
`flops_per_token`), `TokenLayout` / `Group` (token groups and attend rules), `KVCache`,
and the pieces `RMSNorm`, `SwiGLU`, `Attention`, `attend`, `attention_mask`, `layer_kinds`.
"""

from .attention import Attention, Group, KVCache, TokenLayout, attend, attention_mask
from .norms import RMSNorm, SwiGLU
from .transformer import Block, Transformer, layer_kinds

__all__ = [
    "Attention", "Block", "Group", "KVCache", "RMSNorm", "SwiGLU", "TokenLayout", "Transformer",
    "attend", "attention_mask", "layer_kinds",
]
