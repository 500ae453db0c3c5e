"""Fast one-frame passes of the block-causal transformer: the streaming step at small batch.

`Transformer.forward(cache=...)` is general (any T, a cache that grows then slides, masks per shape)
and at batch 1 it is per-op overhead bound: a 38-token pass through 6 layers costs ~7 ms on a 2-core
AVX2 CPU for ~0.08 GFLOP. `StreamingPass` runs the same math for one frame (T = 1) of a fixed batch
with fewer ops and static shapes (docs/transformer.md, "Faster streaming"):

- `RingKVCache`: per temporal layer one preallocated buffer of R slots (R = C, or C + 1 with
  deferred writes); frame t lives in slot t mod R. Every pass writes its frames' K/V into their own
  slots and attends to all R slots under a validity mask (slot s holds the latest frame f ≡ s mod R,
  valid iff t − f ≤ C − 1). A read pass (`write=False`) therefore overwrites only slot t mod R, which
  holds frame t − R — outside the window of t and of every later frame — so it is not observable; a
  write pass then advances `pos`. Nothing is copied when the window slides, and every pass has the
  same shapes (what `torch.compile` needs to run without recompiling). Keys are post-RoPE with
  absolute time positions and softmax attention is a sum over keys, so slot order does not matter:
  outputs equal `Transformer.forward` with a `KVCache` up to float summation order.
- Deferred writes (`defer=True`, what `InteractiveSampler` uses at batch 1): the sampler's write
  pass of frame t (its clean latent re-noised to τ_ctx) needs nothing from frame t + 1, and frame
  t + 1's first denoising pass needs frame t only as keys. `defer(x)` holds frame t (advancing `pos`)
  and the next read pass runs both as one pass over T = 2 frames: in every temporal layer both
  frames' K/V go into their own slots before either attends, each frame with its own validity row —
  frame t the C frames up to t (slot (t + 1) mod R, now frame t + 1, is masked), frame t + 1 the C
  up to t + 1. That is why the ring has C + 1 slots: frame t + 1 takes the slot of frame t − C, which
  neither window holds, where with C slots it would overwrite frame t + 1 − C, the oldest frame of
  t's window. Space layers are per frame; from the last temporal layer on only frame t + 1 is
  computed (frame t is only written). Each frame thus gets the inputs, keys and mask of its own
  one-frame pass: a frame costs K passes instead of K + 1, one of them over two frames (~1.5× a
  one-frame pass at the small profile). `flush()` (or a write pass) runs a held write alone.
- QK-norm gain, RoPE and the attention scale are folded into two tables (A, B) per layer, so a head's
  query or key is `n ⊙ A + roll(n, hd/2) ⊙ B` with n = rms-normalized q/k: one pass for q and k
  together. Derivation: with x = n ⊙ w and RoPE's half layout x' = (x₁ cos − x₂ sin, x₂ cos + x₁ sin),
  A = w ⊙ (cos, cos) and B = roll(w) ⊙ (−sin, sin); query rows also carry 1/√hd (and 1/cap under soft
  capping, as `attend` folds it). Temporal layers' tables depend on the frame index: made once per
  frame for frames (t − 1, t) from RoPE tables built 16 frames at a time; validity masks are memoized
  per slot pattern (once the ring has turned over they repeat every R frames).
- Weights are the `Transformer`'s own parameters, read from its modules once per frame: on CPU the
  four matrices of each layer as contiguous transposed copies (MKL's sgemm is ~15% faster on
  (in, out) than on the transposed view F.linear passes — a second copy of the matrices, 4 MB at the
  small profile), on CUDA the parameters themselves. Copies and gain tables are keyed on the
  parameters' versions (checked once per frame), so weights updated in place (an optimizer step,
  `load_state_dict`) are used from the next frame on — a deferred write with the weights current
  when it runs. Nothing is registered on the model: its state_dict is untouched.
- Only what the caller reads is computed (`prune_plan`): `outputs` names the token slice it reads; a
  `time` layer's slots never mix, so trailing `time` layers run on those slots only, and the `space` /
  `dense` layer before them computes queries, attention and MLP for those rows only (the tokenizer
  decoder: read-outs only after its first layer's keys). Eagerly, a pass that only writes the cache
  (`output=False`) stops after the last temporal layer's K/V.
- The layer stack is a pure function of a `_Spec` (static structure) and tensors (`_run`), so
  `compile=True` compiles it once per architecture, batch and frame count per process, shared by
  every model instance of that shape; in-place weight updates need no recompile. The caller's
  embedding and read-out can run inside it (`embed` / `head`: `DynamicsStream`, `DecodeStream`),
  which saves their eager ops (~0.35 ms per pass at the small profile on a loaded 2-core CPU).
  Compiled, every mask is a tensor (zeros where nothing is masked) and write-only passes run the
  full graph, so a stream never recompiles. If compiling fails (no C++ compiler, an inductor bug), a
  one-line warning is given once per process and the same function runs eagerly.

Dimension letters as in `attention.py`; a pass holds T ≤ 2 consecutive frames: x (B, T, S, D), N = B·S.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from typing import Callable

import torch
import torch.nn.functional as F

from .attention import TokenLayout
from .transformer import Transformer


def param_version(*tensors: torch.Tensor) -> tuple:
    """Identity + in-place version of tensors: changes when a parameter is replaced or updated."""
    return tuple((t.data_ptr(), t._version) for t in tensors)


class RingKVCache:
    """K/V of the last C frames per temporal layer in R ring slots, frame t in slot t mod R (module
    docstring): R = C, or C + 1 for a pass that deferred writes fuse into (`StreamingPass(defer=True)`).

    Buffers: time layers (B, S_l, Hkv, R, hd), dense layers (B, Hkv, R, S, hd) — S_l is the slots
    the layer keeps (all S, or only the read-out slots in a pruned last `time` layer). Zero-filled,
    so masked slots hold finite values (0 · −inf would be NaN otherwise).
    """

    def __init__(self, model: Transformer, batch_size: int, slots: dict[int, int], device, dtype,
                 ring: int | None = None):
        self.batch_size, self.context = batch_size, model.context
        self.ring = R = model.context if ring is None else ring
        if R < model.context:
            raise ValueError(f"a ring of {R} slots cannot hold a window of C = {model.context} frames")
        hd, Hkv = model.head_dim, model.kv_heads
        self.k: dict[int, torch.Tensor] = {}
        self.v: dict[int, torch.Tensor] = {}
        for layer in model.temporal_layers:
            S = slots[layer]
            shape = (batch_size, S, Hkv, R, hd) if model.kinds[layer] == "time" else (batch_size, Hkv, R, S, hd)
            self.k[layer] = torch.zeros(shape, device=device, dtype=dtype)
            self.v[layer] = torch.zeros(shape, device=device, dtype=dtype)
        self.pos = 0  # absolute index of the current (next unwritten) frame
        self.last_input = None  # as `KVCache.last_input`: for models that read the last written frame's inputs

    def __repr__(self):
        return f"RingKVCache(batch={self.batch_size}, pos={self.pos}, context={self.context}, ring={self.ring})"

    @torch.inference_mode()  # the buffers may be inference tensors (made under a sampler's inference_mode)
    def reset(self) -> None:
        self.pos = 0
        self.last_input = None
        for buf in (*self.k.values(), *self.v.values()):
            buf.zero_()

    @property
    def frames(self) -> int:
        """Past frames the current one sees (≤ C − 1)."""
        return min(self.pos, self.context - 1)

    def full(self, pos: int) -> bool:
        """Whether every slot is in the window of the frame at `pos` (decided in Python: no device sync)."""
        return self.ring == self.context and pos >= self.context - 1

    def valid(self, pos: int, device) -> torch.Tensor:
        """(R,) bool: slots holding a frame in the window of the frame at `pos`, its own slot included.
        Slot s holds the latest frame f ≤ pos with f ≡ s (mod R), f = pos − ((pos − s) mod R): in the
        window iff pos − f ≤ C − 1, and written iff f ≥ 0."""
        back = (pos - torch.arange(self.ring, device=device)) % self.ring  # pos − f per slot
        return back <= min(self.context - 1, pos)


# --------------------------------------------------------------------------- the pure layer stack


@dataclasses.dataclass(frozen=True)
class _Spec:
    """Static structure of a streaming pass: everything `_run` branches on (hashable: the compile key)."""

    kinds: tuple[str, ...]
    heads: int
    kv_heads: int
    head_dim: int
    softcap: float | None
    qk_norm: bool
    eps: float  # RMSNorm eps (every norm of the transformer; checked equal at construction)
    out: tuple[int, int]  # token slice the caller reads
    # per layer (take, rows), slices relative to the tokens the layer receives (`prune_plan`)
    plan: tuple[tuple[tuple[int, int] | None, tuple[int, int] | None], ...]
    output: bool  # False: stop after the last temporal layer's K/V (eager only)
    frames: int  # T frames per pass: T − 1 deferred writes, then the frame whose outputs are read
    embed: Callable | None  # (frame, consts) → tokens (B, S, D) of one frame; None: frames are tokens
    head: Callable | None  # (outputs (B, S_out, D), frame, consts) → what a pass returns; None: outputs
    transposed: bool  # matrices as contiguous (in, out) copies (CPU: MKL's sgemm is ~15% faster so)
    batch: int
    tokens: int
    device: str


def prune_plan(kinds: tuple[str, ...], tokens: int, out: tuple[int, int]) -> tuple:
    """Which tokens each layer must compute for the caller to read tokens `out` of the last layer.

    Backwards from the output: a `time` layer's output slot depends only on the same slot's input
    (slots never mix), so it needs just those slots; a `space` / `dense` layer needs every token as a
    key but computes queries, attention output and MLP only for the rows read after it. Returns per
    layer (take, rows): `take` slices the tokens entering a `time` layer, `rows` the query / MLP rows
    of a `space` / `dense` one — both relative to what the layer receives, None = all."""
    need, needs = out, []
    for kind in reversed(kinds):  # (rows needed from the layer's output, rows it needs as input)
        needs.append((need, need if kind == "time" else (0, tokens)))
        need = needs[-1][1]
    plan, cur = [], (0, tokens)
    for kind, (need_out, need_in) in zip(kinds, reversed(needs)):
        take = rows = None
        if kind == "time":
            if need_in != cur:
                take, cur = (need_in[0] - cur[0], need_in[1] - cur[0]), need_in
        else:
            if need_out != cur:
                rows, cur = (need_out[0] - cur[0], need_out[1] - cur[0]), need_out
        plan.append((take, rows))
    assert cur == out, (kinds, tokens, out, plan)
    return tuple(plan)


def _linear(spec: _Spec, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """x Wᵀ, with W as stored (out, in) or, `spec.transposed`, as a contiguous (in, out) copy."""
    return torch.matmul(x, w) if spec.transposed else F.linear(x, w)


def _norm(x: torch.Tensor, eps: float, weight: torch.Tensor | None = None) -> torch.Tensor:
    return F.rms_norm(x, (x.shape[-1],), weight, eps)


def _attend(spec: _Spec, q, k, v, bias):
    """q (N, H, L, hd), already scaled; k/v (N, Hkv, M, hd); bias (L, M) additive or None.
    GQA as `attention.attend`: query head h reads KV head h // G. Soft capping folds the G query heads
    of a KV head into rows of one matmul (as `attend`), the bias broadcast over them."""
    N, H, L, hd = q.shape
    Hkv = k.shape[1]
    if spec.softcap is None:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=1.0, enable_gqa=Hkv != H)
    G = H // Hkv
    logits = torch.tanh(torch.matmul(q.reshape(N, Hkv, G * L, hd), k.transpose(-1, -2)))
    if bias is None:
        logits = logits * spec.softcap
    else:  # (N, Hkv, G, L, M) + (L, M): cap and mask in one pass
        logits = torch.add(bias, logits.view(N, Hkv, G, L, -1), alpha=spec.softcap).view(N, Hkv, G * L, -1)
    return torch.matmul(logits.softmax(dim=-1), v).view(N, H, L, hd)


def _qkv(spec: _Spec, x, w):
    """Pre-norm, fused QKV, QK-norm + RoPE + scale in one table pass on x (B, T, S, D)
    → q (B, T, S, H, hd), k, v (B, T, S, Hkv, hd)."""
    H, Hkv, hd = spec.heads, spec.kv_heads, spec.head_dim
    qkv = _linear(spec, _norm(x, spec.eps, w["norm1"]), w["qkv"])
    qk = qkv[..., : (H + Hkv) * hd].unflatten(-1, (H + Hkv, hd))
    v = qkv[..., (H + Hkv) * hd:].unflatten(-1, (Hkv, hd))
    if spec.qk_norm:  # the gains are in the tables
        qk = _norm(qk, spec.eps)
    A, B = w["A"], w["B"]  # (T or 1, S or 1, H + Hkv or 1, hd): per frame for time / dense layers
    qk = qk * A if B is None else torch.addcmul(qk * A, qk.roll(hd // 2, dims=-1), B)
    return qk[..., :H, :], qk[..., H:, :], v


def _write(kind: str, kb, vb, slots, k, v):
    """Put the T frames' K/V into their ring slots (index_copy_ with a tensor index: one graph for every slot)."""
    if kind == "time":  # (B, S, Hkv, R, hd) ← (B, T, S, Hkv, hd)
        kb.index_copy_(3, slots, k.permute(0, 2, 3, 1, 4))
        vb.index_copy_(3, slots, v.permute(0, 2, 3, 1, 4))
    else:  # dense (B, Hkv, R, S, hd) ← (B, T, S, Hkv, hd)
        kb.index_copy_(2, slots, k.permute(0, 3, 1, 2, 4))
        vb.index_copy_(2, slots, v.permute(0, 3, 1, 2, 4))


def _block(spec: _Spec, kind: str, x, w, shared, rows: slice | None, last: bool):
    """One pre-norm block on T frames x (B, T, S, D); `rows`: queries / MLP for these tokens only
    (`prune_plan`); `last`: for the last frame only (the others are only written: `_run`)."""
    H, hd = spec.heads, spec.head_dim
    q, k, v = _qkv(spec, x, w)
    if kind != "space":  # every frame's K/V into its slot, before any frame attends (a deferred
        _write(kind, w["k"], w["v"], shared["slots"], k, v)  # frame is the next one's past)
    if last:
        q, x = q[:, -1:], x[:, -1:]
    if rows is not None:
        q, x = q[:, :, rows], x[:, :, rows]
    B, T, L = q.shape[:3]
    if kind == "time":  # each slot over the ring: queries (B·S, H, T, hd), keys (B·S, Hkv, R, hd)
        bias = shared["time"]  # (T, R) or None
        if bias is not None and last:
            bias = bias[-1:]
        o = _attend(spec, q.permute(0, 2, 3, 1, 4).reshape(B * L, H, T, hd), w["k"].flatten(0, 1),
                    w["v"].flatten(0, 1), bias)
        o = o.view(B, L, H, T, hd).permute(0, 3, 1, 2, 4).reshape(B, T, L, H * hd)
    elif kind == "space":  # per frame: queries (B·T, H, L, hd) against its own keys (B·T, Hkv, S, hd)
        bias = shared["space"]
        if bias is not None and rows is not None:
            bias = bias[rows]
        o = _attend(spec, q.flatten(0, 1).transpose(1, 2), k.flatten(0, 1).transpose(1, 2),
                    v.flatten(0, 1).transpose(1, 2), bias)  # (B·T, H, L, hd)
        o = o.transpose(1, 2).reshape(B, T, L, H * hd)
    else:  # dense: queries (B, H, T·L, hd) against the ring (B, Hkv, R·S, hd)
        bias = shared["dense"]  # (T, S, R·S) or None
        if bias is not None:
            bias = bias[-1:] if last else bias
            bias = (bias if rows is None else bias[:, rows]).flatten(0, 1)
        o = _attend(spec, q.flatten(1, 2).transpose(1, 2), w["k"].flatten(2, 3), w["v"].flatten(2, 3), bias)
        o = o.transpose(1, 2).reshape(B, T, L, H * hd)
    x = x + _linear(spec, o, w["out"])
    gate, value = _linear(spec, _norm(x, spec.eps, w["norm2"]), w["w13"]).chunk(2, dim=-1)
    return x + _linear(spec, F.silu(gate) * value, w["w2"])


def _run(spec: _Spec, frames: tuple, consts, layers: list[dict], shared: dict):
    """The layer stack on T consecutive frames (each a tokens tensor (B, S, D), or what `spec.embed`
    takes) → `spec.head` of the final-normed outputs (B, S_out, D) of the last frame's `out` tokens
    (or None). Every frame's K/V are written; the frames before the last are only written, so from
    the last temporal layer on (where they last matter, as keys) only the last frame is computed."""
    xs = frames if spec.embed is None else [spec.embed(f, consts) for f in frames]
    x = xs[0][:, None] if len(xs) == 1 else torch.stack(xs, dim=1)  # (B, T, S, D)
    last_temporal = max(i for i, k in enumerate(spec.kinds) if k != "space")
    for i, (kind, w, (take, rows)) in enumerate(zip(spec.kinds, layers, spec.plan)):
        if take is not None:
            x = x[:, :, take[0]:take[1]]
        if not spec.output and i == last_temporal:
            _, k, v = _qkv(spec, x, w)
            _write(kind, w["k"], w["v"], shared["slots"], k, v)
            return None
        x = _block(spec, kind, x, w, shared, None if rows is None else slice(*rows),
                   last=i == last_temporal and x.shape[1] > 1)
    y = _norm(x[:, -1], spec.eps, shared["norm"])
    return y if spec.head is None else spec.head(y, frames[-1], consts)


_BLOCK = 16  # frames whose RoPE tables are built at once (`StreamingPass._rotation_pair`)
_COMPILED: dict[_Spec, object] = {}  # one compiled `_run` per spec, per process
_COMPILE_FAILED: list[str] = []  # the first failure's message: later passes do not retry
_COMPILE_SECONDS: dict[_Spec, float] = {}  # wall time of each spec's first compiled call (the one-off cost)


def _compiled_run(spec: _Spec):
    if spec not in _COMPILED:
        def run(frames, consts, layers, shared):
            return _run(spec, frames, consts, layers, shared)
        # Dynamo keeps its compiled entries on the code object, capped per code object
        # (`recompile_limit`, 8): a fresh code object per spec gives each architecture its own cache.
        run.__code__ = run.__code__.replace(co_name=f"stream_pass_{len(_COMPILED)}")
        _COMPILED[spec] = torch.compile(run, dynamic=False, fullgraph=True)
    return _COMPILED[spec]


def compile_seconds() -> float:
    """Total one-off compile time of the streaming passes in this process so far (first calls)."""
    return sum(_COMPILE_SECONDS.values())


# --------------------------------------------------------------------------- the pass


class StreamingPass:
    """One-frame passes of `model` over frames of `layout` at a fixed batch (module docstring).

    outputs: the token slice the caller reads from each pass (None = all S tokens).
    compile: run the layer stack through `torch.compile` (falls back to eager with a warning).
    defer: allow `defer(x)`, a cache write held back and fused into the next read pass (a ring of
      C + 1 slots instead of C; module docstring, "Deferred writes").
    embed / head: pure functions the caller's embedding and read-out run in, compiled with the stack:
      a pass then takes `embed`'s frame (e.g. latents and per-frame tokens) with `consts` (weights)
      and returns `head(outputs, frame, consts)`. They are part of the compile key: give module-level
      functions or bound methods of frozen dataclasses (equal for equal architectures).
    """

    def __init__(self, model: Transformer, layout: TokenLayout, batch_size: int, outputs: slice | None = None,
                 device=None, dtype=torch.float32, compile: bool = False, defer: bool = False,
                 embed: Callable | None = None, head: Callable | None = None):
        self.model, self.layout, self.batch_size = model, layout, batch_size
        S = self.S = layout.size
        idx = range(S)[outputs if outputs is not None else slice(0, S)]
        if len(idx) == 0 or idx.step != 1:
            raise ValueError(f"outputs={outputs} must be a non-empty contiguous slice of the {S} tokens")
        self.out = slice(idx.start, idx.stop)
        device = device if device is not None else next(model.parameters()).device
        self.device, self.dtype = torch.device(device), dtype
        kinds = model.kinds
        plan = prune_plan(kinds, S, (idx.start, idx.stop))
        blk = model.blocks[0].attn
        qk_norm = not isinstance(blk.q_norm, torch.nn.Identity)
        norms = [model.norm] + [n for b in model.blocks for n in (b.norm1, b.norm2)]
        if qk_norm:
            norms += [n for b in model.blocks for n in (b.attn.q_norm, b.attn.k_norm)]
        if len({n.eps for n in norms}) != 1:
            raise ValueError("StreamingPass assumes one RMSNorm eps throughout the transformer")
        self.spec = _Spec(kinds=kinds, heads=blk.heads, kv_heads=blk.kv_heads, head_dim=blk.head_dim,
                          softcap=model.softcap, qk_norm=qk_norm, eps=norms[0].eps, out=(idx.start, idx.stop),
                          plan=plan, output=True, frames=1, embed=embed, head=head,
                          transposed=self.device.type == "cpu",
                          batch=batch_size, tokens=S, device=str(self.device))
        self._kv_spec = dataclasses.replace(self.spec, output=False)
        self._fused_spec = dataclasses.replace(self.spec, frames=2)  # a deferred write + a read pass
        slots, cur = {}, S  # ring slots per temporal layer: the tokens it receives
        for i, (take, rows) in enumerate(plan):
            cur = cur if take is None else take[1] - take[0]
            if kinds[i] != "space":
                slots[i] = cur
            cur = cur if rows is None else rows[1] - rows[0]
        self.defers = defer
        self.cache = RingKVCache(model, batch_size, slots, self.device, dtype,
                                 ring=model.context + 1 if defer else model.context)
        self.compile_requested = compile
        self.compile = compile and not _COMPILE_FAILED  # turns False if compiling fails
        # the modules holding the parameters, looked up once (their parameters are read every frame)
        self._modules = [(b.norm1, b.norm2, b.attn.q_norm if qk_norm else None, b.attn.k_norm if qk_norm else None,
                          b.attn.qkv, b.attn.out, b.mlp.w13, b.mlp.w2) for b in model.blocks]
        self._final_norm = model.norm
        self._gains_key = self._mats_key = None
        self._pos = None  # the position the per-frame inputs below were gathered for
        self._inputs: dict[int, tuple[list[dict], dict]] = {}  # per frame count T of a pass at `_pos`
        self._rot_block: tuple = (None, {})  # (block index, rotations per temporal kind): `_rotation_pair`
        self._mask_memo: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # `_masks`
        self._pending: tuple | None = None  # a deferred write's (frame, consts)
        R = self.cache.ring
        self._slots = {1: [torch.tensor([s], device=self.device) for s in range(R)],
                       2: [torch.tensor([(s - 1) % R, s], device=self.device) for s in range(R)]}

    def reset(self) -> None:
        self.cache.reset()
        self._pending = None
        self._pos = None

    @property
    def pending(self) -> bool:
        """Whether a deferred write is held (`defer`): the ring lags `cache.pos` by that one frame."""
        return self._pending is not None

    # ------------------------------------------------------------------- tables

    def _gain(self, q_norm, k_norm) -> torch.Tensor:
        """(H + Hkv, hd): QK-norm gains (1 without QK-norm) with the attention scale on the query rows."""
        s = self.spec
        H, Hkv, hd = s.heads, s.kv_heads, s.head_dim
        scale = 1.0 / math.sqrt(hd) / (s.softcap if s.softcap is not None else 1.0)
        if s.qk_norm:
            q, k = q_norm, k_norm
        else:
            q = k = torch.ones(hd, device=self.device, dtype=self.dtype)
        return torch.cat((q.to(self.dtype).expand(H, hd) * scale, k.to(self.dtype).expand(Hkv, hd)))

    def _rotation(self, kind: str, start: int, n: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """RoPE as (cos, cos) and (−sin, sin) tables (n, S or 1, 1, hd) for the frames at times
        start … start + n − 1."""
        rope = self.model._rope(kind, self.layout, torch.arange(start, start + n, device=self.device))
        if rope is None:
            return None
        cos, sin = rope  # (n, S, P)
        if kind == "time":  # no grid axis: every token of the frame gets the same rotation
            cos, sin = cos[:, :1], sin[:, :1]
        return (torch.cat((cos, cos), dim=-1)[:, :, None].to(self.dtype),
                torch.cat((-sin, sin), dim=-1)[:, :, None].to(self.dtype))

    def _tables(self, i: int, rotation) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Layer i's (A, B) for `rotation` (module docstring): (n, S or 1, H + Hkv, hd) each."""
        if rotation is None:
            return self._gains[i][None, None], None
        cos2, sin2 = rotation
        return self._gains[i] * cos2, self._gains_rolled[i] * sin2

    def _bias(self, mask: torch.Tensor) -> torch.Tensor:
        return torch.zeros(mask.shape, device=self.device, dtype=self.dtype).masked_fill_(~mask, float("-inf"))

    def _params(self) -> tuple[list[tuple], list[tuple]]:
        """The parameters as the modules hold them now (the modules were looked up once): per block
        (norm1, norm2, q_norm, k_norm) gains and (qkv, out, w13, w2) matrices."""
        gains = [tuple(m.weight if m is not None else None for m in mods[:4]) for mods in self._modules]
        return gains, [tuple(m.weight for m in mods[4:]) for mods in self._modules]

    def _rotation_pair(self, pos: int) -> dict:
        """Per temporal kind the rotation of frames (pos − 1, pos) as (2, …) tables: slices of tables
        built for `_BLOCK` frames at once (positions b·_BLOCK − 1 … (b + 1)·_BLOCK − 1 overlap by one,
        so a pair never straddles two)."""
        b = pos // _BLOCK
        if self._rot_block[0] != b:
            start = b * _BLOCK - 1  # −1 for block 0: a table for no frame, never unmasked
            kinds = {k for k in self.model.kinds if k != "space"}
            self._rot_block = (b, {k: self._rotation(k, start, _BLOCK + 1) for k in kinds})
        i = pos - (b * _BLOCK - 1)
        return {k: None if r is None else (r[0][i - 1:i + 1], r[1][i - 1:i + 1]) for k, r in self._rot_block[1].items()}

    def _masks(self, pos: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(2, R) validity and additive bias of the ring slots for frames (pos − 1, pos). Once the ring
        has turned over they depend on pos mod R only: memoized per that key (at most 2R entries)."""
        R = self.cache.ring
        key = pos if pos < R else R + pos % R
        if key not in self._mask_memo:
            valid = torch.stack((self.cache.valid(pos - 1, self.device), self.cache.valid(pos, self.device)))
            self._mask_memo[key] = (valid, self._bias(valid))
        return self._mask_memo[key]

    def _refresh(self, pos: int) -> None:
        """Once per frame: parameters read from the modules; gains, static (space-layer) tables and
        the group mask remade when a QK-norm gain changed; transposed matrices when a matrix changed
        (`_matrices`); the temporal layers' tables for frames (pos − 1, pos)."""
        gains, mats = self._params()
        key = param_version(*(g for gs in gains for g in gs[2:] if g is not None))
        if key != self._gains_key:
            self._gains = [self._gain(q, k) for _, _, q, k in gains]
            self._gains_rolled = [g.roll(self.spec.head_dim // 2, dims=-1) for g in self._gains]
            self._space_tables = {i: self._tables(i, self._rotation("space", 0, 1))
                                  for i, k in enumerate(self.model.kinds) if k == "space"}
            self._group = self.layout.group_mask(self.device)
            self._space_bias = None if self.layout.full else self._bias(self._group)
            self._gains_key = key
        self._norms = [gs[:2] for gs in gains]
        self._mats_now = self._matrices(mats)
        rot = self._rotation_pair(pos)
        self._pair_tables = [self._space_tables[i] if k == "space" else self._tables(i, rot[k])
                             for i, k in enumerate(self.model.kinds)]

    def _matrices(self, params: list[tuple]) -> list[dict]:
        """Per layer the four matrices: the parameters themselves, or (`spec.transposed`) contiguous
        transposed copies, remade when a parameter's version changes (checked once per frame) — a
        second copy of the matrices in memory, the price of the faster matmul."""
        if not self.spec.transposed:
            return [dict(zip(("qkv", "out", "w13", "w2"), p)) for p in params]
        key = param_version(*(w for p in params for w in p))
        if self._mats_key != key:
            self._mats = [{k: w.t().contiguous() for k, w in zip(("qkv", "out", "w13", "w2"), p)} for p in params]
            self._mats_key = key
        return self._mats

    def _frame_inputs(self, pos: int, T: int) -> tuple[list[dict], dict]:
        """For a pass over the T ≤ 2 frames ending at time `pos`: per-layer tensors (weights read from
        the model this frame, tables, ring buffers) and the shared inputs (masks as additive biases,
        the ring slots, the final norm's gain). Built once per frame count and frame."""
        if self._pos != pos:
            self._refresh(pos)
            self._inputs, self._pos = {}, pos
        if T not in self._inputs:
            model, S = self.model, self.S
            valid, bias = self._masks(pos)
            valid, bias = valid[2 - T:], bias[2 - T:]  # (T, R)
            zeros = self.compile  # compiled: always a tensor (no recompile when the ring fills)
            full = T == 1 and self.cache.full(pos)
            time_bias = bias if (zeros or not full) else None
            dense_bias = None
            if "dense" in model.kinds and (zeros or not (full and self.layout.full)):
                mask = self._group[None, :, None, :] & valid[:, None, :, None]  # (T, S, R, S)
                dense_bias = self._bias(mask).reshape(T, S, -1)
            space_bias = self._space_bias
            if zeros and space_bias is None and "space" in model.kinds:
                space_bias = torch.zeros(S, S, device=self.device, dtype=self.dtype)
            layers = []
            for i, (kind, (norm1, norm2)) in enumerate(zip(model.kinds, self._norms)):
                A, B = self._pair_tables[i]
                if kind != "space" and A.shape[0] == 2:  # per-frame tables: the last T frames'
                    A, B = A[2 - T:], None if B is None else B[2 - T:]
                # weights by reference, gathered once per frame: in-place updates are seen at once, a
                # parameter replaced by a new tensor from the next frame on
                layers.append({"norm1": norm1, "A": A, "B": B, "norm2": norm2, **self._mats_now[i],
                               "k": self.cache.k.get(i), "v": self.cache.v.get(i)})
            shared = {"slots": self._slots[T][pos % self.cache.ring], "time": time_bias, "dense": dense_bias,
                      "space": space_bias, "norm": self._final_norm.weight}
            self._inputs[T] = (layers, shared)
        return self._inputs[T]

    # ------------------------------------------------------------------- pass

    def _check(self, x) -> None:
        if self.spec.embed is None and x.shape != (self.batch_size, self.S, self.model.width):
            raise ValueError(f"x must be (B={self.batch_size}, S={self.S}, D={self.model.width}), "
                             f"got {tuple(x.shape)}")
        if torch.is_grad_enabled() and (self._final_norm.weight.requires_grad or
                                        (torch.is_tensor(x) and x.requires_grad)):
            raise RuntimeError("the streaming pass is for inference (its ring buffer is written in place): "
                               "run under torch.inference_mode() or torch.no_grad()")

    def _pass(self, spec: _Spec, frames: tuple, consts, pos: int):
        """The layer stack on the T frames ending at time `pos`: compiled (then always the full graph:
        one graph per frame count, write-only passes included) or eagerly."""
        layers, shared = self._frame_inputs(pos, spec.frames)
        if self.compile and _COMPILE_FAILED:
            self.compile = False
        if self.compile:
            spec = dataclasses.replace(spec, output=True)
            try:
                first = spec not in _COMPILE_SECONDS
                t0 = time.perf_counter()
                y = _compiled_run(spec)(frames, consts, layers, shared)
                if first:
                    _COMPILE_SECONDS[spec] = time.perf_counter() - t0
                return y
            except Exception as e:  # noqa: BLE001 — a compiler failure must not stop generation
                msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
                _COMPILE_FAILED.append(f"{type(e).__name__}: {msg}")
                warnings.warn(f"torch.compile of the streaming pass failed ({_COMPILE_FAILED[0]}); "
                              "streaming eagerly", RuntimeWarning, stacklevel=3)
                self.compile = False
        return _run(spec, frames, consts, layers, shared)

    def __call__(self, x, write: bool, output: bool = True, consts=None):
        """x (B, S, D) tokens of the current frame (with `embed`: its frame) → final-normed outputs
        (B, S_out, D) of the `outputs` tokens (with `head`: its result; None when `output=False`).
        `write`: keep this frame (advance the window). A read pass after `defer` runs the deferred
        write with it, as one two-frame pass (with this pass's `consts`)."""
        self._check(x)
        if not (write or output):
            raise ValueError("a pass must write the cache, return outputs, or both")
        pos = self.cache.pos
        if self._pending is not None and not write:  # the deferred frame (at pos − 1) and this one
            y = self._pass(self._fused_spec, (self._pending[0], x), consts, pos)
            self._pending = None
            return y
        self.flush()
        y = self._pass(self.spec if output else self._kv_spec, (x,), consts, pos)
        if write:
            self.cache.pos += 1
        return y if output else None

    def defer(self, x, consts=None) -> None:
        """Keep the frame x — as `self(x, write=True, output=False)` — but run its pass later: with the
        next read pass (one two-frame pass) or alone at `flush`. `cache.pos` advances now. x is held
        by reference (not copied), and the pass reads the weights current when it runs."""
        if not self.defers:
            raise RuntimeError("defer() needs a StreamingPass made with defer=True (a ring of C + 1 slots)")
        self._check(x)
        self.flush()
        self._pending = (x, consts)
        self.cache.pos += 1

    def flush(self) -> None:
        """Run a deferred write now, alone (the one-frame write pass it stands for); nothing if none."""
        if self._pending is not None:
            (x, consts), self._pending = self._pending, None
            self._pass(self._kv_spec, (x,), consts, self.cache.pos - 1)
