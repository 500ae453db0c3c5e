"""Interactive autoregressive generation with the dynamics model (paper §3.2 "At inference time").

Frame after frame, at batch B (1 for interactive use):

1. Start from noise z ~ N(0, I) at τ = 0 and take K steps of size d = 1/K:
   z ← z + d · v̂(z, τ, d), τ ← τ + d; each step is one network pass that attends to the KV
   cache without writing to it (`write=False`). x-prediction outputs are converted to v̂ by the
   objective's parameterization.
2. The finished frame is corrupted to the context signal level τ_ctx with fresh noise,
   z_ctx = (1 − τ_ctx)·ε + τ_ctx·z, and written to the cache in one more pass (`write=True`).
   So a frame costs exactly K + 1 passes, each over one frame of tokens — on the fast path at batch 1
   the write pass is deferred into the next frame's first pass (one pass over both frames, the same
   math: `dreamer4.nn.stream`, "Deferred writes"), so K passes, one of them over two frames.
3. The next action comes from a callback `policy(frame_latent, t) -> action`, given the frame
   just made, or from a fixed action sequence; it conditions the next frame (the action stored at
   step t is the one that led to frame t, `dreamer4.actions`).

Notable choices
- τ_ctx (`SamplingConfig.context_signal`) defaults to 0.9, i.e. 10% noise: τ = 1 is clean, so the
  paper's "τ_ctx = 0.1" read literally would be 90% noise; its intent is slight corruption
  (DESIGN §6). The τ embedding is discrete, so the value is snapped to the K_max grid
  (0.9 → 58/64 ≈ 0.906 at K_max = 64); `InteractiveSampler.context_signal` holds the value used.
- Context frames enter at step size d_min (τ_ctx on the K_max grid is on d_min's grid; any coarser
  d might not contain it). A diffusion-forcing model is always conditioned on d_min
  (`objectives.step_condition`), whatever K.
- `sampling.mean` (K = 1, conditioned on d_min): the frame is the x-estimate from pure noise, the
  posterior mean E[z_t | context, action] that the flow term regresses to — not a sample. For
  PSNR-style continuation checks (the MSE-optimal prediction); blurry where the future is uncertain.
- Generation without context works: the first frame is generated from an empty cache, with its
  action unlabeled unless `first_action` is given (the model learns that case from single images).
- At most C − 1 context frames may be given: the window of C frames includes the frame being
  generated. Longer contexts are an error, not silently cropped.
- Noise is drawn from one generator in a fixed order (per context frame: corruption noise; per
  generated frame: initial noise, then corruption noise), so `generate_uncached` — which
  recomputes the whole sequence in every pass, without a cache — sees the same noise and must
  give the same frames (tested at fp32, rtol 1e-4).

- Two paths, the same frames up to float rounding (both tested against `generate_uncached`):
  the fast path (default, `sampling.fast`) streams on a `DynamicsStream` — one-frame passes on a
  ring-buffer KV cache with folded QK-norm/RoPE tables and only the spatial outputs computed
  (`dreamer4.nn.stream`), context frames written one by one — and at batch 1 defers each frame's
  cache write into the next frame's first pass (`_defer`; `flush` runs a held one) and runs it through
  `torch.compile` (`sampling.compile`; one-off cost per architecture and process, a warning and the
  eager fast path where compiling fails). `sampling.fast=false` (or `fast=False`) is the eager
  reference path on `DynamicsModel.forward` with a `KVCache`; models the fast path does not serve
  (not a `DynamicsModel`, not fp32, autocast on, active dropout) take it too. `path` says which ran.
  A `StreamDecoder` given to the sampler follows its choice. Measured: docs/transformer.md,
  "Faster streaming".

Shapes: B batch, T frames, N_b × D_b the tokenizer bottleneck (frames are (B, 1, N_b, D_b)).
"""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import Tensor

from dreamer4.actions import step_action
from dreamer4.config import ObjectiveConfig, SamplingConfig
from dreamer4.dynamics import DynamicsModel, DynamicsStream
from dreamer4.objectives import PARAMETERIZATIONS, check_steps, corrupt, step_condition

Policy = Callable[[Tensor, int], Any]  # (frame latent (B, N_b, D_b), t) -> action for frame t + 1
Decoder = Callable[[Tensor], Tensor]  # frame latent (B, 1, N_b, D_b) -> pixels


class StreamDecoder:
    """Decoder callback over a causal tokenizer: frame latents → pixels one frame at a time with the
    tokenizer's own KV cache; `InteractiveSampler.reset` resets it.

    fast / compile: as `SamplingConfig.fast` / `.compile` — decode on the tokenizer's `DecodeStream`
    (ring-buffer cache, fused passes; compiled at batch 1) or eagerly with `decode_step`. None = as
    the sampler it is given to says (on its own: the config defaults, fast and compiled).
    """

    def __init__(self, tokenizer, batch_size: int = 1, fast: bool | None = None, compile: bool | None = None):
        self.tokenizer, self.fast, self.compile = tokenizer, fast, compile
        self._stream = None
        self.reset(batch_size)

    def follow(self, fast: bool, compile: bool) -> None:
        """Take a sampler's choices where this decoder was given none."""
        self.fast = fast if self.fast is None else self.fast
        self.compile = compile if self.compile is None else self.compile

    @property
    def path(self) -> str:
        """'compiled', 'fused' or 'eager': how the current stream decodes."""
        if self._stream is None or self.cache is not None:
            return "eager"
        return "compiled" if self._stream.pass_.compile else "fused"

    def _use_fast(self) -> bool:
        p = next(self.tokenizer.parameters())
        return self.fast is not False and p.dtype == torch.float32 and not _autocast_on(p.device) \
            and not (self.tokenizer.training and self.tokenizer.cfg.decoder.dropout > 0)

    def reset(self, batch_size: int) -> None:
        self.batch_size = batch_size
        self.cache = None
        if self._use_fast():
            compile = self.compile is not False and batch_size == 1
            st = self._stream
            if st is None or (st.batch_size, st.pass_.compile_requested) != (batch_size, compile):
                self._stream = self.tokenizer.decode_stream(batch_size, compile)
            self._stream.reset()
        else:
            self.cache = self.tokenizer.init_cache(batch_size)

    @torch.inference_mode()
    def prefill(self, z: Tensor) -> None:
        """Feed context latents (B, T, N_b, D_b) so later frames decode with their past."""
        for t in range(z.shape[1]):
            if self.cache is None:
                self._stream(z[:, t], output=False)
            else:
                self.tokenizer.decode_step(z[:, t], self.cache)

    @torch.inference_mode()
    def __call__(self, z: Tensor) -> Tensor:
        """(B, 1, N_b, D_b) → (B, 1, H, W, 3) float frames in ≈ [0, 1]."""
        if self.cache is None:
            return self._stream(z[:, 0])[:, None]
        return self.tokenizer.decode_step(z[:, 0], self.cache)[:, None]


def _autocast_on(device: torch.device) -> bool:
    return torch.is_autocast_enabled(device.type) if device.type in ("cpu", "cuda") else False


def snap_signal(tau: float, k_max: int) -> float:
    """Nearest signal level on the K_max grid of the discrete τ embedding."""
    if not 0.0 <= tau <= 1.0:
        raise ValueError(f"context signal level τ_ctx={tau} must lie in [0, 1] (1 = clean)")
    return round(tau * k_max) / k_max


def _frame_slice(value, t: int):
    """Frame t of a (B, T, …) action value or mask, kept as (B, 1, …) (None stays None)."""
    if value is None:
        return None
    if isinstance(value, dict):
        return {k: v[:, t:t + 1] for k, v in value.items()}
    return value[:, t:t + 1]


def _cat_actions(actions: list, space) -> Any:
    """Per-step actions in (B, 1, ...) layout → one (B, T, ...) value (None where unlabeled)."""
    if all(a is None for a in actions):
        return None, None
    ref = next(a for a in actions if a is not None)
    B = (ref if torch.is_tensor(ref) else next(iter(ref.values()))).shape[0]
    like = ref if torch.is_tensor(ref) else next(iter(ref.values()))
    mask = torch.tensor([[a is not None for a in actions]] * B, device=like.device)

    def fill(a, like):
        return torch.zeros_like(like) if a is None else a

    if torch.is_tensor(ref):
        return torch.cat([fill(a, ref) for a in actions], dim=1), mask
    return {k: torch.cat([fill(None if a is None else a[k], ref[k]) for a in actions], dim=1)
            for k in ref}, mask


class InteractiveSampler:
    """Stream frames from a `DynamicsModel` with its KV cache (see the module docstring)."""

    def __init__(self, model: DynamicsModel, objective: ObjectiveConfig, sampling: SamplingConfig,
                 decode: Decoder | None = None, steps: int | None = None, context_signal: float | None = None,
                 fast: bool | None = None, compile: bool | None = None):
        self.model, self.objective, self.decode = model, objective, decode
        self.fast = sampling.fast if fast is None else fast
        self.compile = sampling.compile if compile is None else compile
        if isinstance(decode, StreamDecoder):
            decode.follow(self.fast, self.compile)
        self.steps = sampling.steps if steps is None else steps
        check_steps(self.steps, objective.k_max)
        if model.k_max != objective.k_max:
            raise ValueError(f"model was built for K_max={model.k_max}, objective says {objective.k_max}")
        self.context_signal = snap_signal(sampling.context_signal if context_signal is None else context_signal,
                                          objective.k_max)
        self.par = PARAMETERIZATIONS[objective.prediction]
        self.d = 1.0 / self.steps
        self.d_min = 1.0 / objective.k_max
        self.mean = sampling.mean
        if self.mean and self.steps != 1:
            raise ValueError(f"sampling.mean is one pass per frame, got steps={self.steps}")
        self.d_cond = self.d_min if self.mean else step_condition(objective, self.d)
        self.cache = None
        self.stream: DynamicsStream | None = None  # the fast path's state while one is in use
        self.frames = 0  # frames in the stream so far (context + generated)

    @property
    def max_context(self) -> int:
        return self.model.context - 1

    def _noise(self, B: int, generator, device) -> Tensor:
        return torch.randn(B, 1, self.model.latent_tokens, self.model.latent_dim, generator=generator,
                           device=device)

    def _levels(self, B: int, value: float, device) -> Tensor:
        return torch.full((B, 1), value, device=device)

    def _check_context(self, context: Tensor | None) -> int:
        if context is None:
            return 0
        if context.ndim != 4:
            raise ValueError(f"context must be (B, T, N_b, D_b) latents, got {tuple(context.shape)}")
        if context.shape[1] > self.max_context:
            raise ValueError(f"context of {context.shape[1]} frames is longer than the model can attend to: "
                             f"at most C − 1 = {self.max_context} past frames fit in its context C = "
                             f"{self.model.context} (the window includes the frame being generated)")
        return context.shape[1]

    # ----------------------------------------------------------------------- streaming

    @torch.inference_mode()
    def reset(self, batch_size: int = 1, context: Tensor | None = None, context_action=None,
              context_mask: Tensor | None = None, generator: torch.Generator | None = None,
              device: torch.device | str | None = None) -> None:
        """Start a stream: empty cache, then (optionally) prefill `context` (B, Tc, N_b, D_b) clean
        latents with their actions in one write pass (after corrupting them to τ_ctx)."""
        device = device or next(self.model.parameters()).device
        self.batch_size, self.frames = batch_size, 0
        if self._use_fast():
            compile = self.compile and batch_size == 1
            defer = self._defer(batch_size)
            st = self.stream
            if st is None or (st.batch_size, st.pass_.compile_requested, st.pass_.defers) != \
                    (batch_size, compile, defer):
                self.stream = self.model.stream(batch_size, compile, defer)
            self.stream.reset()
            self.cache = self.stream.cache
        else:
            self.stream = None
            self.cache = self.model.init_cache(batch_size)
        if hasattr(self.decode, "reset"):
            self.decode.reset(batch_size)
            if context is not None:
                self.decode.prefill(context)
        Tc = self._check_context(context)
        if Tc:
            B = context.shape[0]
            if B != batch_size:
                raise ValueError(f"context batch {B} != batch_size {batch_size}")
            noise = torch.cat([self._noise(B, generator, device) for _ in range(Tc)], dim=1)
            z_ctx = corrupt(context.to(device), noise, torch.full((B, Tc), self.context_signal, device=device))
            if self.stream is None:
                self.model(z_ctx, torch.full((B, Tc), self.context_signal, device=device),
                           torch.full((B, Tc), self.d_min, device=device), context_action, context_mask,
                           cache=self.cache, write=True)
            else:  # frame by frame: a frame's K/V depend only on it and the frames before (block-causal)
                for t in range(Tc):
                    self.stream.begin(_frame_slice(context_action, t), _frame_slice(context_mask, t))
                    self.stream(z_ctx[:, t:t + 1], self.context_signal, self.d_min, write=True, output=False)
            self.frames = Tc

    @property
    def path(self) -> str:
        """'compiled', 'fused' or 'eager': how the current stream runs (after `reset`)."""
        if self.stream is None:
            return "eager"
        return "compiled" if self.stream.pass_.compile else "fused"

    def _use_fast(self) -> bool:
        """The fast path serves a plain `DynamicsModel` in fp32 without autocast (and without active
        dropout); anything else (e.g. the agent's task-conditioned wrapper) streams eagerly."""
        m = self.model
        if not (self.fast and isinstance(m, DynamicsModel)):
            return False
        p = m.spatial_pos
        return p.dtype == torch.float32 and not _autocast_on(p.device) and \
            not (m.training and m.transformer.blocks[0].drop.p > 0)

    @torch.inference_mode()
    def step(self, action=None, generator: torch.Generator | None = None) -> Tensor:
        """Generate the next frame conditioned on `action` (an int, a (B,)-leading tensor or a dict per
        component, as a policy returns it; None = unlabeled); returns its clean latent
        (B, 1, N_b, D_b). Exactly K read-only passes + 1 write pass; on a deferring fast stream
        (batch 1) the write pass runs with the next frame's first read pass, as one two-frame pass
        (or at `flush`), so the ring lags by this frame until then."""
        if self.cache is None:
            raise RuntimeError("call reset() before step()")
        B = self.batch_size
        device = next(self.model.parameters()).device
        action = step_action(self.model.space, action, B, device)
        mask = None if action is None else torch.ones(B, 1, dtype=torch.bool, device=device)
        z = self._noise(B, generator, device)
        if self.stream is not None:
            return self._fast_step(z, action, mask, generator)
        d_cond = self._levels(B, self.d_cond, device)
        for i in range(self.steps):
            tau = self._levels(B, i * self.d, device)
            out = self.model(z, tau, d_cond, action, mask, cache=self.cache).pred
            z = z + self.d * self.par.to_v(out, z, tau)
        ctx_tau = self._levels(B, self.context_signal, device)
        z_ctx = corrupt(z, self._noise(B, generator, device), ctx_tau)
        self.model(z_ctx, ctx_tau, self._levels(B, self.d_min, device), action, mask, cache=self.cache, write=True)
        self.frames += 1
        return z

    def _fast_step(self, z: Tensor, action, mask, generator) -> Tensor:
        """`step` on the `DynamicsStream`: the same passes, noise draws and updates."""
        st, B = self.stream, self.batch_size
        st.begin(action, mask)
        for i in range(self.steps):
            tau = i * self.d
            out = st(z, tau, self.d_cond)
            z = z + self.d * self.par.to_v(out, z, st._levels(tau))
        z_ctx = corrupt(z, self._noise(B, generator, z.device), st._levels(self.context_signal))
        if st.pass_.defers:  # its pass runs with the next frame's first one (or at `flush`)
            st.defer(z_ctx, self.context_signal, self.d_min)
        else:
            st(z_ctx, self.context_signal, self.d_min, write=True, output=False)
        self.frames += 1
        return z

    @staticmethod
    def _defer(batch_size: int) -> bool:
        """Whether the fast path defers each frame's cache write into the next frame's first pass
        (`DynamicsStream.defer`: K passes per frame instead of K + 1, one of them over two frames).
        At batch 1 — interactive streaming, where a frame's latency is what counts — it does; batched
        streams (evaluation rollouts) keep K + 1 one-frame passes, bit for bit as before deferral
        (the quality gate's stored frames are batched)."""
        return batch_size == 1

    @torch.inference_mode()
    def flush(self) -> None:
        """Run the last frame's deferred cache write now, so the ring holds every frame made so far
        (the fast path otherwise runs it with the next frame's first pass); nothing to do elsewhere."""
        if self.stream is not None:
            self.stream.flush()

    # ----------------------------------------------------------------------- rollouts

    def generate(self, frames: int, batch_size: int = 1, context: Tensor | None = None, context_action=None,
                 context_mask: Tensor | None = None, policy: Policy | None = None, actions=None,
                 first_action=None, generator: torch.Generator | None = None, decode: bool = False) -> dict:
        """Generate `frames` frames after `context` (None: from nothing; the start frame is generated).

        Actions for the generated frames: `actions` (B, frames, …) given up front, or `policy`
        called after each frame, `policy(latent (B, N_b, D_b), t) -> action for frame t + 1`
        (ints, tensors (B,)/(B, n) or dicts per component; None = unlabeled). The first generated
        frame's action is `actions[:, 0]` or `first_action` (None = unlabeled).
        Returns {"z": (B, frames, N_b, D_b), "action": per-frame actions, "pixels": decoded frames
        (B, frames, …) when `decode` and the sampler has a decoder}.
        """
        if policy is not None and actions is not None:
            raise ValueError("give either a policy or a fixed action sequence, not both")
        if decode and self.decode is None:
            raise ValueError("decode=True but the sampler has no decoder callback")
        self._check_actions(actions, frames)
        if context is not None:
            batch_size = context.shape[0]
        device = next(self.model.parameters()).device
        self.reset(batch_size, context, context_action, context_mask, generator, device)
        action = self._fixed(actions, 0) if actions is not None else first_action
        out_z, out_a, pixels = [], [], []
        for t in range(frames):
            z = self.step(action, generator)
            out_z.append(z)
            out_a.append(action)
            if decode:
                pixels.append(self.decode(z))
            if t + 1 < frames:
                if actions is not None:
                    action = self._fixed(actions, t + 1)
                elif policy is not None:
                    action = policy(z[:, 0], t)
                else:
                    action = None
        result = {"z": torch.cat(out_z, dim=1), "action": out_a}
        if decode:
            result["pixels"] = torch.cat(pixels, dim=1)
        return result

    @staticmethod
    def _check_actions(actions, frames: int) -> None:
        if actions is None:
            return
        T = (actions if torch.is_tensor(actions) else next(iter(actions.values()))).shape[1]
        if T < frames:
            raise ValueError(f"fixed actions cover {T} frames, {frames} are to be generated")

    @staticmethod
    def _fixed(actions, t: int):
        """Step t of a (B, T, …) action value (tensor or dict per component)."""
        if isinstance(actions, dict):
            return {k: v[:, t] for k, v in actions.items()}
        return actions[:, t]

    @torch.inference_mode()
    def generate_uncached(self, frames: int, batch_size: int = 1, context: Tensor | None = None,
                          context_action=None, context_mask: Tensor | None = None, policy: Policy | None = None,
                          actions=None, first_action=None, generator: torch.Generator | None = None) -> dict:
        """Reference for `generate`: every pass recomputes the whole sequence (all earlier frames as
        corrupted context plus the current frame) without a KV cache; same noise, same results."""
        if policy is not None and actions is not None:
            raise ValueError("give either a policy or a fixed action sequence, not both")
        model, space = self.model, self.model.space
        device = next(model.parameters()).device
        self._check_actions(actions, frames)
        Tc = self._check_context(context)
        if context is not None:
            batch_size = context.shape[0]
        B = batch_size
        seq, taus, ds, acts = [], [], [], []
        if Tc:
            noise = torch.cat([self._noise(B, generator, device) for _ in range(Tc)], dim=1)
            seq.append(corrupt(context.to(device), noise, torch.full((B, Tc), self.context_signal, device=device)))
            taus.append(torch.full((B, Tc), self.context_signal, device=device))
            ds.append(torch.full((B, Tc), self.d_min, device=device))
            if context_action is None:
                acts += [None] * Tc
            else:
                acts += [step_action(space, self._fixed(context_action, t), B, device) for t in range(Tc)]
                if context_mask is not None:
                    acts = [a if bool(context_mask[:, t].all()) else None for t, a in enumerate(acts)]
        raw = self._fixed(actions, 0) if actions is not None else first_action
        action = step_action(space, raw, B, device)
        out_z = []
        for t in range(frames):
            z = self._noise(B, generator, device)
            step_acts = acts + [action]
            a_all, m_all = _cat_actions(step_acts, space)
            for i in range(self.steps):
                tau = self._levels(B, i * self.d, device)
                z_all = torch.cat(seq + [z], dim=1)
                tau_all = torch.cat(taus + [tau], dim=1)
                d_all = torch.cat(ds + [self._levels(B, self.d_cond, device)], dim=1)
                out = model(z_all, tau_all, d_all, a_all, m_all).pred[:, -1:]
                z = z + self.d * self.par.to_v(out, z, tau)
            out_z.append(z)
            seq.append(corrupt(z, self._noise(B, generator, device), self._levels(B, self.context_signal, device)))
            taus.append(self._levels(B, self.context_signal, device))
            ds.append(self._levels(B, self.d_min, device))
            acts.append(action)
            if t + 1 < frames:
                if actions is not None:
                    raw = self._fixed(actions, t + 1)
                elif policy is not None:
                    raw = policy(z[:, 0], t)
                else:
                    raw = None
                action = step_action(space, raw, B, device)
        return {"z": torch.cat(out_z, dim=1)}
