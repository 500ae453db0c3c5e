"""The interactive dynamics model (paper §3.2 "Architecture", `fig:model` b).

A block-causal space/time transformer (`dreamer4.nn.Transformer`) over interleaved per-frame token
blocks. The tokenizer's representation z (B, T, N_b, D_b) in [−1, 1] is reshaped to N_z spatial
tokens of N_b·D_b / N_z channels and projected linearly to the model width. Per frame, in order:

    action   S_a tokens  `dreamer4.actions.ActionEncoder` (components summed + learned embedding)
    shortcut 1 token     discrete embeddings of τ (index τ·K_max) and d (index log2(1/d)),
                         concatenated and projected
    register S_r tokens  learned (omitted when S_r = 0)
    spatial  N_z tokens  linear projection of z_τ + a learned embedding per slot
    agent    A tokens    optional slot for the agent phases: it attends to every group, no other
                         group attends to it (in space or time), so the task cannot leak into
                         the world model's predictions (§3.3)

The output per spatial token is projected back to its channels and reshaped to (B, T, N_b, D_b):
a velocity or a clean-latent estimate, as `ObjectiveConfig.prediction` says (the model does not
care which; `dreamer4.objectives` interprets it).

Notable choices
- Spatial slots get a learned position embedding: the paper's latents carry no image grid, and the
  transformer's RoPE gives grid-less tokens no spatial rotation, so without it space attention
  could not tell slots apart.
- `spatial_layout: grid` (our tokenizer's latents sit on the patch grid): token j holds one block
  of that grid (e.g. 2×2 latents) instead of N_b·D_b / N_z consecutive values of the flat reshape,
  and space attention gets 2D RoPE on the block grid. In Crafter's player-centred view a move
  shifts the whole frame by one tile; on the grid that is "read the neighbour", the same relative
  offset for every token, while packed tokens straddle latents and rows (docs/dynamics.md).
- Single images (`single_image` (B,) True, ~30% of a batch, DESIGN §5): such an item's T frames
  are run as B·T independent one-frame sequences (tokens reshaped (B, T) → (B·T, 1)), so they have
  no temporal context at all — equivalent to masking their attention across time, without
  needing a per-item mask in the transformer. Their action labels are dropped (the action that
  led to a frame is meaningless without the frame before it); so the model also learns the
  unconditional "no context, no action" case that starts a generation without context.
- `context_skip` (not in the paper, off by default; x-prediction): the network predicts the residual
  from the least-squares estimate of the clean frame from its own noised input and the previous
  frame's (`skip_gains`, from the latents' second moments; EDM's c_skip with the previous frame
  added). An untrained model is then the best linear copy of the last frame: at a clean previous
  frame and τ = 0, copy-last-frame. A stream's first frame and single images have no previous
  frame; when streaming, the last written frame's input is kept on the KV cache.
- τ and d are taken as floats and must lie on the K_max grid (τ ∈ {0, 1/K_max, …, 1}, d = 1/k for
  k ∈ {1, 2, …, K_max}); anything else is an error that names the value.

Dimension letters: B batch, T frames, N_b × D_b the tokenizer bottleneck, N_z spatial tokens,
C channels per spatial token, S tokens per frame, D model width, A agent tokens.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

from dreamer4.actions import ActionEncoder, ActionValue, get_action_space
from dreamer4.config import Config, DynamicsConfig, TransformerConfig
from dreamer4.errors import ConfigError
from dreamer4.nn import KVCache, TokenLayout, Transformer
from dreamer4.nn.stream import StreamingPass, param_version


class DynamicsOutput(NamedTuple):
    pred: Tensor  # (B, T, N_b, D_b): v̂ or ẑ1 per the objective's parameterization
    agent: Tensor | None  # (B, T, A, D) agent-token outputs, None without an agent slot


def resolve_channels(spatial_tokens: int, channels: int | None, latent_tokens: int, latent_dim: int) -> int:
    """Channels per spatial token; N_z · C must equal the tokenizer's N_b · D_b."""
    total = latent_tokens * latent_dim
    if spatial_tokens < 1:
        raise ConfigError(f"dynamics.spatial_tokens={spatial_tokens} must be ≥ 1")
    if channels is None:
        if total % spatial_tokens:
            raise ConfigError(
                f"dynamics.spatial_tokens={spatial_tokens} must divide the tokenizer's N_b·D_b = "
                f"{latent_tokens}·{latent_dim} = {total} (the representation is reshaped to N_z tokens)")
        return total // spatial_tokens
    if spatial_tokens * channels != total:
        raise ConfigError(
            f"dynamics.spatial_tokens·channels = {spatial_tokens}·{channels} = {spatial_tokens * channels} "
            f"must equal the tokenizer's N_b·D_b = {latent_tokens}·{latent_dim} = {total}")
    return channels


def spatial_blocks(spatial_tokens: int, latent_tokens: int, latent_grid: tuple[int, int] | None
                   ) -> tuple[int, int]:
    """`spatial_layout: grid`: the (rows, cols) block of the latent grid each spatial token holds —
    N_b / N_z latents, as square as the grid allows (2 → 1×2, 4 → 2×2, 8 → 2×4)."""
    if latent_grid is None:
        raise ConfigError("dynamics.spatial_layout='grid' needs latents on the patch grid "
                          "(tokenizer.latent_layout 'patch_grid' or 'patch_aligned'); it is 'free'")
    gh, gw = latent_grid
    if latent_tokens % spatial_tokens:
        raise ConfigError(f"dynamics.spatial_layout='grid': spatial_tokens={spatial_tokens} must divide the "
                          f"tokenizer's {latent_tokens} latents ({gh}×{gw} grid)")
    n = latent_tokens // spatial_tokens
    # Never empty: bh = gcd(n, gh) tiles the rows and then n / bh divides gw, as n divides gh·gw.
    fits = [(bh, n // bh) for bh in range(1, n + 1) if n % bh == 0 and gh % bh == 0 and gw % (n // bh) == 0]
    return min(fits, key=lambda b: (abs(b[0] - b[1]), b[0]))


@dataclasses.dataclass(frozen=True)
class LatentTokens:
    """Latents (B, T, N_b, D_b) ↔ spatial tokens (B, T, N_z, C): the flat reshape, or grid blocks
    (module docstring). Static sizes only, so the streaming pass can compile it (`_StreamIO`)."""

    latent_tokens: int
    latent_dim: int
    spatial_tokens: int
    channels: int
    latent_grid: tuple[int, int] | None
    blocks: tuple[int, int] | None

    def to_tokens(self, z: Tensor) -> Tensor:
        B, T = z.shape[:2]
        if self.blocks is None:
            return z.reshape(B, T, self.spatial_tokens, self.channels)
        (gh, gw), (bh, bw) = self.latent_grid, self.blocks
        z = z.reshape(B, T, gh // bh, bh, gw // bw, bw, self.latent_dim).permute(0, 1, 2, 4, 3, 5, 6)
        return z.reshape(B, T, self.spatial_tokens, self.channels)

    def from_tokens(self, x: Tensor) -> Tensor:
        B, T = x.shape[:2]
        if self.blocks is None:
            return x.reshape(B, T, self.latent_tokens, self.latent_dim)
        (gh, gw), (bh, bw) = self.latent_grid, self.blocks
        x = x.reshape(B, T, gh // bh, gw // bw, bh, bw, self.latent_dim).permute(0, 1, 2, 4, 3, 5, 6)
        return x.reshape(B, T, self.latent_tokens, self.latent_dim)


class DynamicsModel(nn.Module):
    """f_θ(z_τ, τ, d, a) → per-spatial-token prediction. Arguments = `DynamicsConfig` fields plus
    the tokenizer's bottleneck shape and K_max (`from_config` fills them from a `Config`)."""

    def __init__(
        self,
        latent_tokens: int,
        latent_dim: int,
        k_max: int,
        spatial_tokens: int = 32,
        channels: int | None = None,
        registers: int = 4,
        action_tokens: int = 1,
        agent_tokens: int = 0,
        action_space: str = "crafter",
        transformer: TransformerConfig | None = None,
        spatial_layout: str = "packed",
        latent_grid: tuple[int, int] | None = None,
        context_skip: bool = False,
    ):
        super().__init__()
        transformer = transformer or TransformerConfig()
        if k_max < 1 or k_max & (k_max - 1):
            raise ConfigError(f"objective.k_max={k_max} must be a power of two")
        for name, value in (("registers", registers), ("agent_tokens", agent_tokens)):
            if value < 0:
                raise ConfigError(f"dynamics.{name}={value} must be ≥ 0")
        self.latent_tokens, self.latent_dim, self.k_max = latent_tokens, latent_dim, k_max
        self.spatial_tokens = spatial_tokens
        self.channels = resolve_channels(spatial_tokens, channels, latent_tokens, latent_dim)
        if spatial_layout not in ("packed", "grid"):
            raise ConfigError(f"dynamics.spatial_layout={spatial_layout!r} must be 'packed' or 'grid'")
        self.blocks = spatial_blocks(spatial_tokens, latent_tokens, latent_grid) if spatial_layout == "grid" else None
        token_grid = None if self.blocks is None else (latent_grid[0] // self.blocks[0],
                                                       latent_grid[1] // self.blocks[1])
        self.latent_grid = latent_grid
        self.token_map = LatentTokens(latent_tokens, latent_dim, spatial_tokens, self.channels,
                                    None if latent_grid is None else tuple(latent_grid),
                                    None if self.blocks is None else tuple(self.blocks))
        self.registers, self.action_tokens, self.agent_tokens = registers, action_tokens, agent_tokens
        self.space = get_action_space(action_space)
        D = self.width = transformer.width

        self.transformer = Transformer.from_config(transformer)
        self.context = self.transformer.context
        groups = [("action", action_tokens), ("shortcut", 1)]
        if registers:
            groups.append(("register", registers))
        groups.append(("spatial", spatial_tokens, token_grid))
        world = [g[0] for g in groups]
        if agent_tokens:
            groups.append(("agent", agent_tokens))
        attend = {name: world for name in world}
        if agent_tokens:
            attend["agent"] = world + ["agent"]  # agents read everything; nothing reads agents
        self.layout = TokenLayout(groups, attend)
        self._slices = {g[0]: self.layout.slice(g[0]) for g in groups}

        self.action_encoder = ActionEncoder(self.space, action_tokens, D)
        self.levels = int(math.log2(k_max)) + 1  # d ∈ {1, 1/2, …, 1/K_max}
        self.tau_embed = nn.Embedding(k_max + 1, D // 2)  # τ ∈ {0, 1/K_max, …, 1}
        self.d_embed = nn.Embedding(self.levels, D - D // 2)
        self.shortcut_proj = nn.Linear(D, D)
        self.register_tokens = nn.Parameter(torch.randn(registers, D) * 0.02) if registers else None
        self.spatial_in = nn.Linear(self.channels, D)
        self.spatial_pos = nn.Parameter(torch.randn(spatial_tokens, D) * 0.02)
        self.agent_tokens_init = nn.Parameter(torch.randn(agent_tokens, D) * 0.02) if agent_tokens else None
        self.spatial_out = nn.Linear(D, self.channels)
        for emb in (self.tau_embed, self.d_embed):
            nn.init.normal_(emb.weight, std=0.02)
        nn.init.zeros_(self.spatial_out.weight)  # start at a zero prediction (DiT-style zero init)
        nn.init.zeros_(self.spatial_out.bias)
        self.context_skip = context_skip
        if context_skip:  # second moments of the clean latents per channel (init_context_skip sets them)
            self.register_buffer("skip_m2", torch.ones(latent_dim))
            self.register_buffer("skip_m11", torch.ones(latent_dim))

    @classmethod
    def from_config(cls, cfg: Config, dynamics: DynamicsConfig | None = None) -> DynamicsModel:
        """Built from `dynamics` (default `cfg.dynamics`) and the tokenizer's bottleneck in `cfg`."""
        from dreamer4.tokenizer import latent_grid

        dc = dynamics or cfg.dynamics
        if dc.context_skip and cfg.objective.prediction != "x":
            raise ConfigError("dynamics.context_skip=true adds the previous frame to a clean-latent "
                              f"prediction; it needs objective.prediction='x', got {cfg.objective.prediction!r}")
        return cls(latent_tokens=cfg.tokenizer.num_latents, latent_dim=cfg.tokenizer.bottleneck_dim,
                   k_max=cfg.objective.k_max, latent_grid=latent_grid(cfg.tokenizer),
                   **{f.name: getattr(dc, f.name) for f in dataclasses.fields(DynamicsConfig)})

    def to_tokens(self, z: Tensor) -> Tensor:
        """(B, T, N_b, D_b) → (B, T, N_z, C): the flat reshape, or grid blocks (module docstring)."""
        return self.token_map.to_tokens(z)

    def from_tokens(self, x: Tensor) -> Tensor:
        """The inverse of `to_tokens`."""
        return self.token_map.from_tokens(x)

    # ----------------------------------------------------------------------- indices

    def tau_index(self, tau: Tensor) -> Tensor:
        idx = torch.round(tau * self.k_max)
        bad = ((idx - tau * self.k_max).abs() > 1e-3) | (idx < 0) | (idx > self.k_max)
        if bool(bad.any()):
            raise ValueError(f"signal level τ={float(tau[bad][0]):.6g} is not on the K_max={self.k_max} "
                             f"grid {{0, 1/{self.k_max}, …, 1}}")
        return idx.long()

    def d_index(self, d: Tensor) -> Tensor:
        k = 1.0 / d.clamp_min(1e-12)
        idx = torch.round(torch.log2(k))
        bad = ((2.0 ** idx - k).abs() > 1e-3 * k) | (idx < 0) | (idx >= self.levels)
        if bool(bad.any()):
            raise ValueError(f"step size d={float(d[bad][0]):.6g} is not 1/k for k ∈ {{1, 2, 4, …, {self.k_max}}}")
        return idx.long()

    # ----------------------------------------------------------------------- tokens

    def embed(self, z: Tensor, tau: Tensor, d: Tensor, action: ActionValue | None = None,
              action_mask: Tensor | None = None, agent: Tensor | None = None) -> Tensor:
        """Inputs → tokens (B, T, S, D)."""
        B, T = z.shape[:2]
        if z.shape[2:] != (self.latent_tokens, self.latent_dim):
            raise ValueError(f"z must be (B, T, N_b={self.latent_tokens}, D_b={self.latent_dim}), "
                             f"got {tuple(z.shape)}")
        if tau.shape != (B, T) or d.shape != (B, T):
            raise ValueError(f"tau {tuple(tau.shape)} and d {tuple(d.shape)} must be (B, T) = {(B, T)}")
        dtype = self.spatial_pos.dtype
        spatial = self.spatial_in(self.to_tokens(z).to(dtype)) + self.spatial_pos
        sc = torch.cat((self.tau_embed(self.tau_index(tau)), self.d_embed(self.d_index(d))), dim=-1)
        parts = [self.action_encoder(action, action_mask, (B, T)).to(spatial.dtype),
                 self.shortcut_proj(sc)[:, :, None]]
        if self.registers:
            parts.append(self.register_tokens.expand(B, T, -1, -1))
        parts.append(spatial)
        if self.agent_tokens:
            if agent is None:
                agent = self.agent_tokens_init.expand(B, T, -1, -1)
            elif agent.shape != (B, T, self.agent_tokens, self.width):
                raise ValueError(f"agent inputs must be (B, T, A={self.agent_tokens}, D={self.width}), "
                                 f"got {tuple(agent.shape)}")
            parts.append(agent.to(spatial.dtype))
        elif agent is not None:
            raise ValueError("agent inputs given but the model has no agent slot (dynamics.agent_tokens=0)")
        return torch.cat([p.to(spatial.dtype) for p in parts], dim=2)

    def readout(self, h: Tensor) -> DynamicsOutput:
        B, T = h.shape[:2]
        pred = self.from_tokens(self.spatial_out(h[:, :, self._slices["spatial"]]))  # (B, T, N_b, D_b)
        agent = h[:, :, self._slices["agent"]] if self.agent_tokens else None
        return DynamicsOutput(pred, agent)

    # ----------------------------------------------------------------------- forward

    def forward(self, z: Tensor, tau: Tensor, d: Tensor, action: ActionValue | None = None,
                action_mask: Tensor | None = None, single_image: Tensor | None = None,
                agent: Tensor | None = None, cache: KVCache | None = None, write: bool = False) -> DynamicsOutput:
        """z_τ (B, T, N_b, D_b), τ and d (B, T) → prediction (B, T, N_b, D_b) (+ agent outputs).

        action: values of the action space with leading dims (B, T) (see `dreamer4.actions`);
            None = unlabeled. action_mask (B, T): False = unlabeled step.
        single_image (B,) bool: run those items without temporal context (module docstring).
        cache / write: stream the T frames after the cached ones (`dreamer4.nn.Transformer`).
        """
        skip = self._context_skip(z, tau, single_image, cache, write) if self.context_skip else None
        out = self._forward(z, tau, d, action, action_mask, single_image, agent, cache, write)
        return out if skip is None else out._replace(pred=out.pred + skip.to(out.pred.dtype))

    def _forward(self, z, tau, d, action, action_mask, single_image, agent, cache, write) -> DynamicsOutput:
        B, T = z.shape[:2]
        if single_image is not None:
            single_image = single_image.bool()
            assert single_image.shape == (B,), f"single_image must be (B,) = ({B},), got {tuple(single_image.shape)}"
            if action is not None and bool(single_image.any()):
                if action_mask is None:
                    action_mask = torch.ones(B, T, dtype=torch.bool, device=z.device)
                action_mask = action_mask & ~single_image[:, None]
        x = self.embed(z, tau, d, action, action_mask, agent)
        if single_image is None or not bool(single_image.any()) or T == 1:
            return self.readout(self._transform(x, cache, write))
        if cache is not None:
            raise ValueError("single_image items cannot be streamed with a KV cache")
        S, D = x.shape[2:]
        h = torch.empty_like(x)
        seq = ~single_image
        if bool(seq.any()):
            h[seq] = self._transform(x[seq])
        img = x[single_image]  # (B_i, T, S, D) → (B_i·T, 1, S, D): every frame its own sequence
        h[single_image] = self._transform(img.reshape(-1, 1, S, D)).reshape(img.shape)
        return self.readout(h)

    def _transform(self, x: Tensor, cache: KVCache | None = None, write: bool = False) -> Tensor:
        compiled = self.__dict__.get("_compiled_transformer")
        if compiled is not None and self.training and cache is None:
            return compiled(x, self.layout)
        return self.transformer(x, self.layout, cache=cache, write=write)

    def compile_for_training(self) -> None:
        """`torch.compile` the transformer for training-mode forwards without a cache (`train.compile`):
        inductor fuses the many small element-wise ops (norms, RoPE, casts) that take half of an eager
        CPU step. Evaluation and streaming stay eager (no compile of the cache paths). Shapes are
        dynamic because the batch splits into sequences and single images by a random count and T
        alternates. Kept out of the module tree, so state_dict keys are unchanged."""
        self.__dict__["_compiled_transformer"] = torch.compile(self.transformer, dynamic=True)

    # ----------------------------------------------------------------------- context skip

    @torch.no_grad()
    def init_context_skip(self, z: Tensor) -> None:
        """Set the skip's second moments from clean training latents z (B, T, N_b, D_b), T ≥ 2."""
        if not self.context_skip:
            raise ValueError("init_context_skip: the model has no context skip (dynamics.context_skip=false)")
        z = z.double()
        self.skip_m2.copy_(z.square().mean(dim=(0, 1, 2)))
        self.skip_m11.copy_((z[:, 1:] * z[:, :-1]).mean(dim=(0, 1, 2)))

    def skip_gains(self, tau: Tensor, tau_prev: Tensor, has_prev: Tensor) -> tuple[Tensor, Tensor]:
        """Gains (…, D_b) of the least-squares estimate of z_t from its input z̃_t = τ z_t + (1 − τ) ε
        and the previous frame's z̃_{t−1} = τ′ z_{t−1} + (1 − τ′) ε′, for latents with second moments
        m2 = E[z²], m11 = E[z_t z_{t−1}] per channel and unit Gaussian noise: w = Σ⁻¹ c with
        Σ = [[τ² m2 + (1 − τ)², τ τ′ m11], [τ τ′ m11, τ′² m2 + (1 − τ′)²]], c = [τ m2, τ′ m11].
        At τ = 1 it is (1, 0) (the clean input itself); where `has_prev` is False, τ′ = 0."""
        m2, m11 = self.skip_m2.float(), self.skip_m11.float()
        t, p = tau.float()[..., None], (tau_prev.float() * has_prev.float())[..., None]
        a = t**2 * m2 + (1 - t) ** 2 + 1e-6
        d = p**2 * m2 + (1 - p) ** 2 + 1e-6
        b = t * p * m11
        c1, c2 = t * m2, p * m11
        det = a * d - b * b
        return (d * c1 - b * c2) / det, (a * c2 - b * c1) / det

    def _context_skip(self, z: Tensor, tau: Tensor, single_image: Tensor | None, cache: KVCache | None,
                      write: bool) -> Tensor:
        """w_cur ⊙ z̃_t + w_prev ⊙ z̃_{t−1} per frame (`skip_gains`). When streaming, the previous
        frame of the first new one is the last frame written to `cache`, kept on it."""
        B = z.shape[0]
        last = cache.last_input if cache is not None and cache.frames else None
        prev_z = torch.cat((last[0] if last else z.new_zeros(B, 1, *z.shape[2:]), z[:, :-1]), dim=1)
        prev_tau = torch.cat((last[1] if last else tau.new_zeros(B, 1), tau[:, :-1]), dim=1)
        has_prev = torch.ones_like(tau, dtype=torch.bool)
        if last is None:
            has_prev[:, 0] = False
        if single_image is not None:
            has_prev &= ~single_image.bool()[:, None]
        w_cur, w_prev = self.skip_gains(tau, prev_tau, has_prev)
        if cache is not None and write:
            cache.last_input = (z[:, -1:].detach(), tau[:, -1:].detach())
        return w_cur[:, :, None] * z + w_prev[:, :, None] * prev_z

    # ----------------------------------------------------------------------- helpers

    def init_cache(self, batch_size: int) -> KVCache:
        return self.transformer.init_cache(batch_size)

    def stream(self, batch_size: int, compile: bool = False, defer: bool = False) -> DynamicsStream:
        """One-frame passes at a fixed batch with a ring-buffer cache (`DynamicsStream`)."""
        return DynamicsStream(self, batch_size, compile, defer)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @property
    def tokens_per_frame(self) -> int:
        return self.layout.size


@dataclasses.dataclass(frozen=True)
class _StreamIO:
    """`DynamicsStream`'s embedding and read-out as pure functions of a frame (z_τ (B, 1, N_b, D_b),
    action tokens (B, S_a, D), shortcut token (1, 1, D)) and the weights (`consts`): the
    `StreamingPass` embed / head, compiled with the layer stack. Static fields only, so equal
    architectures share one compiled graph."""

    latents: LatentTokens
    registers: bool
    agent: bool

    def embed(self, frame: tuple, consts: dict) -> Tensor:
        """→ the frame's tokens (B, S, D): action, shortcut, registers, spatial, agent (the layout's order)."""
        z, action, shortcut = frame
        B = z.shape[0]
        spatial = torch.nn.functional.linear(self.latents.to_tokens(z)[:, 0].to(consts["bias"].dtype),
                                             consts["w_in"]) + consts["bias"]
        parts = [action, shortcut.expand(B, 1, -1)]
        if self.registers:
            parts.append(consts["registers"].expand(B, -1, -1))
        parts.append(spatial)
        if self.agent:
            parts.append(consts["agent"].expand(B, -1, -1))
        return torch.cat(parts, dim=1)

    def head(self, h: Tensor, frame: tuple, consts: dict) -> Tensor:
        """Final-normed spatial outputs (B, N_z, D) → prediction (B, 1, N_b, D_b)."""
        return self.latents.from_tokens(torch.nn.functional.linear(h, consts["w_out"], consts["b_out"])[:, None])


class DynamicsStream:
    """The forward pass for one frame (T = 1) of a fixed batch, on a `dreamer4.nn.stream.StreamingPass`
    (ring-buffer KV cache, folded QK-norm/RoPE tables, only the spatial outputs computed): the fast path
    of `InteractiveSampler`. `stream(z, tau, d, write)` equals `model(z, tau, d, action, mask,
    cache=cache, write=write).pred` for the action given to `begin`, up to float summation order.

    Per frame `begin(action, mask)` encodes the action once (it is the same for the K + 1 passes);
    each (τ, d) pair's shortcut token is embedded once and reused, keyed on the parameters' versions,
    as are the spatial input bias and position embedding: weights changed in place are picked up at the
    next `begin`. The embedding of z_τ and the read-out run inside the pass (`_StreamIO`: compiled with
    it). Agent tokens, if the model has a slot, enter as their learned initial value (their outputs are
    not computed); single images are not streamed. `defer=True`: `defer(z, tau, d)` keeps a frame with
    its pass fused into the next read pass (`StreamingPass.defer`).
    """

    def __init__(self, model: DynamicsModel, batch_size: int, compile: bool = False, defer: bool = False):
        self.model, self.batch_size = model, batch_size
        self.device, dtype = model.spatial_pos.device, model.spatial_pos.dtype
        io = _StreamIO(model.token_map, bool(model.registers), bool(model.agent_tokens))
        self.pass_ = StreamingPass(model.transformer, model.layout, batch_size, model._slices["spatial"],
                                   self.device, dtype, compile, defer, embed=io.embed, head=io.head)
        self._memo: dict = {}
        self._key = None
        self._action = None
        self._consts: dict | None = None

    @property
    def cache(self):
        return self.pass_.cache

    @property
    def frames(self) -> int:
        """Frames written so far (a deferred one included)."""
        return self.pass_.cache.pos

    def reset(self) -> None:
        self.pass_.reset()
        self._action = None

    def _refresh(self) -> None:
        m = self.model
        key = param_version(m.tau_embed.weight, m.d_embed.weight, m.shortcut_proj.weight, m.shortcut_proj.bias,
                            m.spatial_in.bias, m.spatial_pos)
        if key != self._key:
            self._memo = {"spatial_bias": m.spatial_in.bias + m.spatial_pos}
            self._key = key
        # the weights the pass's embedding and read-out read (by reference: in-place updates are seen)
        self._consts = {"w_in": m.spatial_in.weight, "bias": self._memo["spatial_bias"],
                        "registers": m.register_tokens, "agent": m.agent_tokens_init,
                        "w_out": m.spatial_out.weight, "b_out": m.spatial_out.bias}

    def begin(self, action: ActionValue | None, action_mask: Tensor | None) -> None:
        """Start a frame: encode its action ((B, 1, …) values, as `DynamicsModel.forward` takes them)."""
        self._refresh()
        B, m = self.batch_size, self.model
        self._action = m.action_encoder(action, action_mask, (B, 1))[:, 0].to(m.spatial_pos.dtype)  # (B, S_a, D)

    def _shortcut(self, tau: float, d: float) -> Tensor:
        key = ("shortcut", tau, d)
        if key not in self._memo:
            m = self.model
            t, dd = torch.full((1, 1), tau, device=self.device), torch.full((1, 1), d, device=self.device)
            sc = torch.cat((m.tau_embed(m.tau_index(t)), m.d_embed(m.d_index(dd))), dim=-1)
            self._memo[key] = m.shortcut_proj(sc)  # (1, 1, D)
        return self._memo[key]

    def _levels(self, value: float) -> Tensor:
        key = ("levels", value)
        if key not in self._memo:
            self._memo[key] = torch.full((self.batch_size, 1), value, device=self.device)
        return self._memo[key]

    def _frame(self, z: Tensor, tau: float, d: float) -> tuple:
        """What the pass embeds (`_StreamIO.embed`): z_τ with this frame's action and (τ, d) tokens."""
        if self._action is None:
            raise RuntimeError("call begin(action, mask) before a pass")
        m, B = self.model, self.batch_size
        if z.shape != (B, 1, m.latent_tokens, m.latent_dim):
            raise ValueError(f"z must be (B={B}, 1, N_b={m.latent_tokens}, D_b={m.latent_dim}), got {tuple(z.shape)}")
        return z, self._action, self._shortcut(tau, d)

    def __call__(self, z: Tensor, tau: float, d: float, write: bool = False, output: bool = True) -> Tensor | None:
        """z_τ (B, 1, N_b, D_b) at signal level τ and step d (floats on the K_max grid) → prediction
        (B, 1, N_b, D_b), or None with `output=False` (a pass that only writes the cache)."""
        m = self.model
        frame = self._frame(z, tau, d)
        skip = None
        if m.context_skip:  # before the pass: the skip reads the last frame written so far
            if output:
                skip = m._context_skip(z, self._levels(tau), None, self.pass_.cache, write)
            else:
                self.pass_.cache.last_input = (z, self._levels(tau))
        pred = self.pass_(frame, write, output, self._consts)
        if pred is None:
            return None
        return pred if skip is None else pred + skip.to(pred.dtype)

    def defer(self, z: Tensor, tau: float, d: float) -> None:
        """Keep the frame z_τ — as `self(z, tau, d, write=True, output=False)` — with its pass fused
        into the next read pass (`StreamingPass.defer`; the stream must be made with `defer=True`)."""
        frame = self._frame(z, tau, d)
        if self.model.context_skip:
            self.pass_.cache.last_input = (z, self._levels(tau))
        self.pass_.defer(frame, self._consts)

    def flush(self) -> None:
        """Run a deferred write now (`StreamingPass.flush`)."""
        self.pass_.flush()
