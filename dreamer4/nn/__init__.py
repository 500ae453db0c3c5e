"""Neural-network building blocks: the efficient block-causal space/time transformer (paper §3.4).

Public API (see docs/transformer.md): `Transformer` (+ `from_config`, `init_cache`,
`flops_per_token`), `TokenLayout` / `Group` (token groups and attend rules), `KVCache`,
`StreamingPass` / `RingKVCache` (fast one-frame passes, `stream.py`), and the pieces `RMSNorm`,
`SwiGLU`, `Attention`, `attend`, `attention_mask`, `layer_kinds`.
"""

from .attention import Attention, Group, KVCache, TokenLayout, attend, attention_mask
from .norms import RMSNorm, SwiGLU
from .stream import RingKVCache, StreamingPass
from .transformer import Block, Transformer, layer_kinds

__all__ = [
    "Attention", "Block", "Group", "KVCache", "RMSNorm", "RingKVCache", "StreamingPass", "SwiGLU", "TokenLayout",
    "Transformer",
    "attend", "attention_mask", "layer_kinds",
]
