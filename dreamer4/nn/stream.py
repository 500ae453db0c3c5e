"""Fast one-frame passes of the block-causal transformer: the streaming step at small batch.

`Transformer.forward(cache=...)` is general (any T, a cache that grows then slides, masks per shape)
and at batch 1 it is per-op overhead bound: a 38-token pass through 6 layers costs ~7 ms on a 2-core
AVX2 CPU for ~0.08 GFLOP. `StreamingPass` runs the same math for one frame (T = 1) of a fixed batch
with fewer ops and static shapes (docs/transformer.md, "Faster streaming"):

- `RingKVCache`: per temporal layer one preallocated buffer of C slots; frame t lives in slot t mod C.
  Every pass writes the current frame's K/V into its own slot and attends to all C slots under a
  validity mask. A read pass (`write=False`) therefore overwrites only slot t mod C, which holds frame
  t − C — outside the window of t and of every later frame — so it is not observable; a write pass
  then advances `pos`. Nothing is copied when the window slides, and every pass has the same shapes
  (what `torch.compile` needs to run without recompiling). Keys are post-RoPE with absolute time
  positions and softmax attention is a sum over keys, so slot order does not matter: outputs equal
  `Transformer.forward` with a `KVCache` up to float summation order.
- QK-norm gain, RoPE and the attention scale are folded into two tables (A, B) per layer, so a head's
  query or key is `n ⊙ A + roll(n, hd/2) ⊙ B` with n = rms-normalized q/k: one pass for q and k
  together. Derivation: with x = n ⊙ w and RoPE's half layout x' = (x₁ cos − x₂ sin, x₂ cos + x₁ sin),
  A = w ⊙ (cos, cos) and B = roll(w) ⊙ (−sin, sin); query rows also carry 1/√hd (and 1/cap under soft
  capping, as `attend` folds it). Temporal layers' tables depend on the frame index and are rebuilt
  once per frame.
- Weights are the `Transformer`'s own parameters, gathered once per frame: on CPU the four matrices
  of each layer as contiguous transposed copies (MKL's sgemm is ~15% faster on (in, out) than on the
  transposed view F.linear passes — a second copy of the matrices, 4 MB at the small profile), on CUDA
  the parameters themselves. Copies and gain tables are keyed on the parameters' versions (checked
  once per frame), so weights updated in place (an optimizer step, `load_state_dict`) are used from
  the next frame on. Nothing is registered on the model: its state_dict is untouched.
- Only what the caller reads is computed (`prune_plan`): `outputs` names the token slice it reads; a
  `time` layer's slots never mix, so trailing `time` layers run on those slots only, and the `space` /
  `dense` layer before them computes queries, attention and MLP for those rows only (the tokenizer
  decoder: read-outs only after its first layer's keys). Eagerly, a pass that only writes the cache
  (`output=False`) stops after the last temporal layer's K/V.
- The layer stack is a pure function of a `_Spec` (static structure) and tensors (`_run`), so
  `compile=True` compiles it once per architecture and batch per process, shared by every model
  instance of that shape; in-place weight updates need no recompile. Compiled, every mask is a tensor
  (zeros where nothing is masked) and write-only passes run the full graph (one graph, not two), so
  a stream never recompiles. If compiling fails (no C++ compiler, an inductor bug), a one-line warning
  is given once per process and the same function runs eagerly.

Dimension letters as in `attention.py`; here every tensor is one frame: x (B, S, D), N = B·S.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings

import torch
import torch.nn.functional as F

from .attention import TokenLayout
from .transformer import Transformer


def param_version(*tensors: torch.Tensor) -> tuple:
    """Identity + in-place version of tensors: changes when a parameter is replaced or updated."""
    return tuple((t.data_ptr(), t._version) for t in tensors)


class RingKVCache:
    """K/V of the last C frames per temporal layer, frame t in slot t mod C (module docstring).

    Buffers: time layers (B, S_l, Hkv, C, hd), dense layers (B, Hkv, C, S, hd) — S_l is the slots
    the layer keeps (all S, or only the read-out slots in a pruned last `time` layer). Zero-filled,
    so masked slots hold finite values (0 · −inf would be NaN otherwise).
    """

    def __init__(self, model: Transformer, batch_size: int, slots: dict[int, int], device, dtype):
        self.batch_size, self.context = batch_size, model.context
        C, hd, Hkv = model.context, model.head_dim, model.kv_heads
        self.k: dict[int, torch.Tensor] = {}
        self.v: dict[int, torch.Tensor] = {}
        for layer in model.temporal_layers:
            S = slots[layer]
            shape = (batch_size, S, Hkv, C, hd) if model.kinds[layer] == "time" else (batch_size, Hkv, C, S, hd)
            self.k[layer] = torch.zeros(shape, device=device, dtype=dtype)
            self.v[layer] = torch.zeros(shape, device=device, dtype=dtype)
        self.pos = 0  # absolute index of the current (next unwritten) frame
        self.last_input = None  # as `KVCache.last_input`: for models that read the last written frame's inputs

    def __repr__(self):
        return f"RingKVCache(batch={self.batch_size}, pos={self.pos}, context={self.context})"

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

    def valid(self, device) -> torch.Tensor:
        """(C,) bool: slots holding a frame in the current frame's window (its own slot included)."""
        if self.pos >= self.context - 1:
            return torch.ones(self.context, dtype=torch.bool, device=device)
        return torch.arange(self.context, device=device) <= self.pos  # frames 0..pos sit in slots 0..pos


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
    """Pre-norm, fused QKV, QK-norm + RoPE + scale in one table pass → q (B, S, H, hd), k, v (B, S, Hkv, hd)."""
    H, Hkv, hd = spec.heads, spec.kv_heads, spec.head_dim
    qkv = _linear(spec, _norm(x, spec.eps, w["norm1"]), w["qkv"])
    qk = qkv[..., : (H + Hkv) * hd].unflatten(-1, (H + Hkv, hd))
    v = qkv[..., (H + Hkv) * hd:].unflatten(-1, (Hkv, hd))
    if spec.qk_norm:  # the gains are in the tables
        qk = _norm(qk, spec.eps)
    A, B = w["A"], w["B"]
    qk = qk * A if B is None else torch.addcmul(qk * A, qk.roll(hd // 2, dims=-1), B)
    return qk[:, :, :H], qk[:, :, H:], v


def _write(kind: str, kb, vb, slot, k, v):
    """Put the frame's K/V into its ring slot (index_copy_ with a tensor index: one graph for every slot)."""
    if kind == "time":  # (B, S, Hkv, C, hd) ← (B, S, Hkv, 1, hd)
        kb.index_copy_(3, slot, k.unsqueeze(3))
        vb.index_copy_(3, slot, v.unsqueeze(3))
    else:  # dense (B, Hkv, C, S, hd) ← (B, Hkv, 1, S, hd)
        kb.index_copy_(2, slot, k.transpose(1, 2).unsqueeze(2))
        vb.index_copy_(2, slot, v.transpose(1, 2).unsqueeze(2))


def _block(spec: _Spec, kind: str, x, w, shared, rows: slice | None):
    """One pre-norm block on one frame; `rows`: queries / MLP for these tokens only (`prune_plan`)."""
    H, Hkv, hd = spec.heads, spec.kv_heads, spec.head_dim
    q, k, v = _qkv(spec, x, w)
    B, S = q.shape[:2]
    if rows is not None:
        q, x = q[:, rows], x[:, rows]
    L = q.shape[1]
    if kind == "time":  # each slot over the ring: queries (B·S, H, 1, hd), keys (B·S, Hkv, C, hd)
        _write(kind, w["k"], w["v"], shared["slot"], k, v)
        o = _attend(spec, q.reshape(B * S, H, 1, hd), w["k"].flatten(0, 1), w["v"].flatten(0, 1), shared["time"])
        o = o.reshape(B, S, H * hd)
    else:  # space / dense: queries (B, H, L, hd) against keys (B, Hkv, M, hd)
        if kind == "space":
            keys, vals, bias = k.transpose(1, 2), v.transpose(1, 2), shared["space"]
        else:
            _write(kind, w["k"], w["v"], shared["slot"], k, v)
            keys, vals, bias = w["k"].flatten(2, 3), w["v"].flatten(2, 3), shared["dense"]
        if bias is not None and rows is not None:
            bias = bias[rows]
        o = _attend(spec, q.transpose(1, 2), keys, vals, bias)  # (B, H, L, hd)
        o = o.transpose(1, 2).reshape(B, L, H * hd)
    x = x + _linear(spec, o, w["out"])
    gate, value = _linear(spec, _norm(x, spec.eps, w["norm2"]), w["w13"]).chunk(2, dim=-1)
    return x + _linear(spec, F.silu(gate) * value, w["w2"])


def _run(spec: _Spec, x: torch.Tensor, layers: list[dict], shared: dict) -> torch.Tensor | None:
    """The layer stack on one frame x (B, S, D) → final-normed outputs of the `out` tokens (or None)."""
    last_temporal = max(i for i, k in enumerate(spec.kinds) if k != "space")
    for i, (kind, w, (take, rows)) in enumerate(zip(spec.kinds, layers, spec.plan)):
        if take is not None:
            x = x[:, take[0]:take[1]]
        if not spec.output and i == last_temporal:
            _, k, v = _qkv(spec, x, w)
            _write(kind, w["k"], w["v"], shared["slot"], k, v)
            return None
        x = _block(spec, kind, x, w, shared, None if rows is None else slice(*rows))
    return _norm(x, spec.eps, shared["norm"])


_COMPILED: dict[_Spec, object] = {}  # one compiled `_run` per spec, per process
_COMPILE_FAILED: list[str] = []  # the first failure's message: later passes do not retry
_COMPILE_SECONDS: dict[_Spec, float] = {}  # wall time of each spec's first compiled call (the one-off cost)


def _compiled_run(spec: _Spec):
    if spec not in _COMPILED:
        def run(x, layers, shared):
            return _run(spec, x, layers, shared)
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
    """

    def __init__(self, model: Transformer, layout: TokenLayout, batch_size: int, outputs: slice | None = None,
                 device=None, dtype=torch.float32, compile: bool = False):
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
                          plan=plan, output=True, transposed=self.device.type == "cpu", batch=batch_size,
                          tokens=S, device=str(self.device))
        self._kv_spec = dataclasses.replace(self.spec, output=False)
        slots, cur = {}, S  # ring slots per temporal layer: the tokens it receives
        for i, (take, rows) in enumerate(plan):
            cur = cur if take is None else take[1] - take[0]
            if kinds[i] != "space":
                slots[i] = cur
            cur = cur if rows is None else rows[1] - rows[0]
        self.cache = RingKVCache(model, batch_size, slots, self.device, dtype)
        self.compile_requested = compile
        self.compile = compile and not _COMPILE_FAILED  # turns False if compiling fails
        self._gains_key = self._mats_key = None
        self._frame_key = None
        self._slots = [torch.tensor([s], device=self.device) for s in range(model.context)]

    def reset(self) -> None:
        self.cache.reset()
        self._frame_key = None

    # ------------------------------------------------------------------- tables

    def _gain(self, attn) -> torch.Tensor:
        """(H + Hkv, hd): QK-norm gains (1 without QK-norm) with the attention scale on the query rows."""
        s = self.spec
        H, Hkv, hd = s.heads, s.kv_heads, s.head_dim
        scale = 1.0 / math.sqrt(hd) / (s.softcap if s.softcap is not None else 1.0)
        if s.qk_norm:
            q, k = attn.q_norm.weight, attn.k_norm.weight
        else:
            q = k = torch.ones(hd, device=self.device, dtype=self.dtype)
        return torch.cat((q.to(self.dtype).expand(H, hd) * scale, k.to(self.dtype).expand(Hkv, hd)))

    def _rotation(self, kind: str, pos: int) -> tuple[torch.Tensor, torch.Tensor] | None:
        """RoPE as (cos, cos) and (−sin, sin) tables (1, S or 1, 1, hd) for a frame at time `pos`."""
        rope = self.model._rope(kind, self.layout, torch.arange(pos, pos + 1, device=self.device))
        if rope is None:
            return None
        cos, sin = rope[0][0], rope[1][0]  # (S, P)
        if kind == "time":  # no grid axis: every token of the frame gets the same rotation
            cos, sin = cos[:1], sin[:1]
        return (torch.cat((cos, cos), dim=-1)[None, :, None].to(self.dtype),
                torch.cat((-sin, sin), dim=-1)[None, :, None].to(self.dtype))

    def _tables(self, gain: torch.Tensor, rotation) -> tuple[torch.Tensor, torch.Tensor | None]:
        if rotation is None:
            return gain[None, None], None
        cos2, sin2 = rotation
        return gain * cos2, gain.roll(self.spec.head_dim // 2, dims=-1) * sin2

    def _bias(self, mask: torch.Tensor) -> torch.Tensor:
        return torch.zeros(mask.shape, device=self.device, dtype=self.dtype).masked_fill_(~mask, float("-inf"))

    def _refresh_gains(self) -> None:
        """Per-layer gains and the static (space-layer) tables and mask, when any parameter changed."""
        model = self.model
        key = param_version(*(p for b in model.blocks for p in
                              ((b.attn.q_norm.weight, b.attn.k_norm.weight) if self.spec.qk_norm else ())))
        if key == self._gains_key:
            return
        self._gains = [self._gain(b.attn) for b in model.blocks]
        self._space_tables = {i: self._tables(self._gains[i], self._rotation("space", 0))
                              for i, k in enumerate(model.kinds) if k == "space"}
        full = self.layout.full
        self._group = self.layout.group_mask(self.device)
        self._space_bias = None if full else self._bias(self._group)
        self._gains_key = key

    def _matrices(self) -> list[dict]:
        """Per layer the four matrices: the parameters themselves, or (`spec.transposed`) contiguous
        transposed copies, remade when a parameter's version changes (checked once per frame) — a
        second copy of the matrices in memory, the price of the faster matmul."""
        blocks = self.model.blocks
        params = [(b.attn.qkv.weight, b.attn.out.weight, b.mlp.w13.weight, b.mlp.w2.weight) for b in blocks]
        if not self.spec.transposed:
            return [dict(zip(("qkv", "out", "w13", "w2"), p)) for p in params]
        key = param_version(*(w for p in params for w in p))
        if self._mats_key != key:
            self._mats = [{k: w.t().contiguous() for k, w in zip(("qkv", "out", "w13", "w2"), p)} for p in params]
            self._mats_key = key
        return self._mats

    def _frame_inputs(self) -> tuple[list[dict], dict]:
        """Per-layer tensors (weights read from the model now, tables, ring buffers) and the shared
        per-frame inputs (masks as additive biases, the ring slot, the final norm's gain)."""
        pos = self.cache.pos
        if self._frame_key is None or self._frame_key[0] != pos:  # once per frame: gains may have changed
            self._refresh_gains()
        key = (pos, self._gains_key)
        if self._frame_key != key:
            model, C, S = self.model, self.model.context, self.S
            valid = self.cache.valid(self.device)
            everything = pos >= C - 1  # the ring is full (decided in Python: no device sync)
            zeros = self.compile  # compiled: always a tensor (no recompile when the ring fills)
            time_bias = self._bias(valid)[None] if (zeros or not everything) else None  # (1, C)
            dense_bias = None
            if "dense" in model.kinds and (zeros or not (everything and self.layout.full)):
                dense_bias = self._bias(self._group[:, None, :] & valid[None, :, None]).reshape(S, C * S)
            space_bias = self._space_bias
            if zeros and space_bias is None and "space" in model.kinds:
                space_bias = torch.zeros(S, S, device=self.device, dtype=self.dtype)
            rot = {k: self._rotation(k, pos) for k in set(model.kinds) if k != "space"}
            self._tables_now = [self._space_tables[i] if k == "space" else self._tables(self._gains[i], rot[k])
                                for i, k in enumerate(model.kinds)]
            # Weights by reference, gathered once per frame: in-place updates are seen at once, a
            # parameter replaced by a new tensor from the next frame on.
            mats = self._matrices()
            self._layers = []
            for i, b in enumerate(model.blocks):
                A, B = self._tables_now[i]
                self._layers.append({"norm1": b.norm1.weight, "A": A, "B": B, "norm2": b.norm2.weight,
                                     **mats[i], "k": self.cache.k.get(i), "v": self.cache.v.get(i)})
            self._shared = {"slot": self._slots[pos % C], "time": time_bias, "dense": dense_bias,
                            "space": space_bias, "norm": model.norm.weight}
            self._frame_key = key
        return self._layers, self._shared

    # ------------------------------------------------------------------- pass

    def __call__(self, x: torch.Tensor, write: bool, output: bool = True) -> torch.Tensor | None:
        """x (B, S, D) tokens of the current frame → final-normed outputs (B, S_out, D) of the
        `outputs` tokens (None when `output=False`). `write`: keep this frame (advance the window)."""
        if x.shape != (self.batch_size, self.S, self.model.width):
            raise ValueError(f"x must be (B={self.batch_size}, S={self.S}, D={self.model.width}), "
                             f"got {tuple(x.shape)}")
        if not (write or output):
            raise ValueError("a pass must write the cache, return outputs, or both")
        if torch.is_grad_enabled() and (x.requires_grad or self.model.norm.weight.requires_grad):
            raise RuntimeError("the streaming pass is for inference (its ring buffer is written in place): "
                               "run under torch.inference_mode() or torch.no_grad()")
        layers, shared = self._frame_inputs()
        y, ran = None, False
        if self.compile and _COMPILE_FAILED:
            self.compile = False
        if self.compile:
            try:
                first = self.spec not in _COMPILE_SECONDS
                t0 = time.perf_counter()
                y, ran = _compiled_run(self.spec)(x, layers, shared), True
                if first:
                    _COMPILE_SECONDS[self.spec] = time.perf_counter() - t0
            except Exception as e:  # noqa: BLE001 — a compiler failure must not stop generation
                msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
                _COMPILE_FAILED.append(f"{type(e).__name__}: {msg}")
                warnings.warn(f"torch.compile of the streaming pass failed ({_COMPILE_FAILED[0]}); "
                              "streaming eagerly", RuntimeWarning, stacklevel=2)
                self.compile = False
        if not ran:
            y = _run(self.spec if output else self._kv_spec, x, layers, shared)
        if write:
            self.cache.pos += 1
        return y if output else None
