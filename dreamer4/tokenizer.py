"""Causal tokenizer (paper §3.1, `eq:tok`): frames ⇄ continuous latents (B, T, N_b, D_b).

Dimension letters: B batch, T frames, H×W pixels (after padding), p patch size,
P = (H/p)·(W/p) patches per frame, N = N_b latent tokens, Db = D_b bottleneck channels,
D transformer width (encoder and decoder may differ).

Encoder, per frame: P patch tokens (linear patch embedding + learned position embedding)
followed by N learned latent tokens, through the block-causal transformer of `dreamer4.nn`
with the attend rule *patches → patches; latents → patches, latents* (in space and, being
block-causal, over the past frames of the window). The latents' outputs → Linear(D, Db) →
tanh are the representation z.
Decoder, per frame: N tokens = Linear(Db, D)(z) + a learned per-latent embedding (so the
decoder knows which latent is which), followed by P learned read-out tokens, with the rule
*latents → latents; read-outs → read-outs, latents*. Read-out outputs → Linear(D, p·p·3) →
pixels. So reconstruction flows only through the tanh bottleneck.

Causality: both transformers are causal in time (sliding window of `context` frames), so
frame t's latents and reconstruction depend on frames ≤ t only, and `encode_step` /
`decode_step` stream one frame at a time with a KV cache, equal to the full pass.

MAE (training only, `mask=True`): per image p ~ U(0, mask_prob_max) and each patch is
replaced by a learned mask embedding with probability p (before the position embedding is
added, so masked tokens still know where they are). The loss covers every pixel.

Loss terms (`Tokenizer.loss`, raw and un-normalised): `mse` over [0, 1] pixels and `lpips`
(`dreamer4.metrics.perceptual.LPIPS`). The trainer divides each by its running RMS and
weights them 1 and `lpips_weight` (`dreamer4.train.loop.RunningRMS`, `weighted_sum`).

Pixels enter as uint8 (or float in [0, 1]), are scaled to [-1, 1] for the network, and
`decode` returns float frames in [0, 1] (unclamped; `to_uint8` rounds and clamps).
Frames are zero-padded by `pad` = (rows below, cols right) before patchifying and cropped
after decoding: the paper pads 360×640 to 384×640; on Crafter 64×64, whose 9×9 tile grid has
a 7-pixel unit starting at pixel 0, patch 7 with pad (6, 6) makes every patch one tile.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from dreamer4.config import TokenizerConfig
from dreamer4.nn import KVCache, TokenLayout, Transformer
from dreamer4.nn.stream import StreamingPass


def to_unit(frames: torch.Tensor) -> torch.Tensor:
    """uint8 [0, 255] or float [0, 1] frames → float32 [0, 1]."""
    if frames.dtype == torch.uint8:
        return frames.float() / 255.0
    return frames.float()


def to_uint8(frames: torch.Tensor) -> torch.Tensor:
    """float [0, 1] frames → uint8 (rounded, clamped)."""
    return (frames.detach().float().clamp(0, 1) * 255.0).round().to(torch.uint8)


def unpatchify(patches: torch.Tensor, grid: tuple[int, int], patch: int, height: int, width: int) -> torch.Tensor:
    """(B, T, P, p·p·3) in [-1, 1] → (B, T, h, W, 3) in [0, 1], padding cropped (`Tokenizer.unpatchify`)."""
    B, T = patches.shape[:2]
    (gh, gw), p = grid, patch
    x = patches.reshape(B, T, gh, gw, p, p, 3).permute(0, 1, 2, 4, 3, 5, 6)
    x = x.reshape(B, T, gh * p, gw * p, 3)[:, :, :height, :width]
    return x * 0.5 + 0.5


def patch_grid(cfg: TokenizerConfig) -> tuple[int, int]:
    """(rows, cols) of the patch grid of the padded frame."""
    p = cfg.patch
    ph = (cfg.image_height if cfg.image_height is not None else cfg.image_size) + cfg.pad[0]
    pw = cfg.image_size + cfg.pad[1]
    if ph % p or pw % p:
        raise ValueError(f"patch={p} must divide the padded frame {ph}×{pw}")
    return ph // p, pw // p


def latent_grid(cfg: TokenizerConfig) -> tuple[int, int] | None:
    """(rows, cols) of the latents when they sit on the patch grid (latent i = patch i), else None."""
    return patch_grid(cfg) if cfg.latent_layout != "free" else None


@dataclasses.dataclass
class TokenizerCache:
    """Streaming state of `encode_step` / `decode_step` (each side has its own KV cache)."""

    encoder: KVCache
    decoder: KVCache


class Tokenizer(nn.Module):
    """The causal tokenizer; built from `cfg.tokenizer` (a `TokenizerConfig`)."""

    def __init__(self, cfg: TokenizerConfig):
        super().__init__()
        self.cfg = cfg
        p = cfg.patch
        self.height = cfg.image_height if cfg.image_height is not None else cfg.image_size
        self.width = cfg.image_size
        self.grid = patch_grid(cfg)
        self.num_patches = self.grid[0] * self.grid[1]
        self.num_latents, self.bottleneck_dim = cfg.num_latents, cfg.bottleneck_dim
        patch_dim = p * p * 3
        De, Dd = cfg.encoder.width, cfg.decoder.width
        P, N = self.num_patches, cfg.num_latents

        self.aligned = cfg.latent_layout == "patch_aligned"
        if cfg.latent_layout != "free" and N != P:
            raise ValueError(f"latent_layout={cfg.latent_layout!r} needs num_latents == patches ({P}), got {N}")
        grid = latent_grid(cfg)
        self.enc_layout = TokenLayout(
            [("patches", P, self.grid), ("latents", N, grid)],
            attend={"patches": ["patches"], "latents": ["patches", "latents"]})
        self.dec_layout = TokenLayout(
            [("latents", N, grid), ("readout", P, self.grid)],
            attend={"latents": ["latents"], "readout": ["readout", "latents"]})

        self.patch_embed = nn.Linear(patch_dim, De)
        self.patch_pos = nn.Parameter(torch.randn(P, De) * 0.02)
        self.mask_token = nn.Parameter(torch.randn(De) * 0.02)
        self.latent_tokens = nn.Parameter(torch.randn(N, De) * 0.02)
        self.encoder = Transformer.from_config(cfg.encoder)
        self.to_bottleneck = nn.Linear(De, cfg.bottleneck_dim)

        self.from_bottleneck = nn.Linear(cfg.bottleneck_dim, Dd)
        self.latent_pos = nn.Parameter(torch.randn(N, Dd) * 0.02)
        self.readout_tokens = nn.Parameter(torch.randn(P, Dd) * 0.02)
        self.decoder = Transformer.from_config(cfg.decoder)
        self.to_pixels = nn.Linear(Dd, patch_dim)
        nn.init.zeros_(self.to_pixels.weight)  # start from a flat grey image: a calm first loss
        nn.init.zeros_(self.to_pixels.bias)

    # ----------------------------------------------------------------------- pixels ⇄ patches

    def patchify(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, h, W, 3) in [0, 1] → (B, T, P, p·p·3) in [-1, 1], zero-padded to the grid."""
        B, T, h, W, C = x.shape
        assert (h, W, C) == (self.height, self.width, 3), f"expected frames ({self.height}, {self.width}, 3), got {x.shape}"
        if any(self.cfg.pad):  # black below / right (channels-last: pad W, then H)
            x = torch.nn.functional.pad(x, (0, 0, 0, self.cfg.pad[1], 0, self.cfg.pad[0]))
        x = x * 2.0 - 1.0
        (gh, gw), p = self.grid, self.cfg.patch
        x = x.reshape(B, T, gh, p, gw, p, C).permute(0, 1, 2, 4, 3, 5, 6)
        return x.reshape(B, T, gh * gw, p * p * C)

    def unpatchify(self, patches: torch.Tensor) -> torch.Tensor:
        """(B, T, P, p·p·3) in [-1, 1] → (B, T, h, W, 3) in [0, 1], padding cropped."""
        return unpatchify(patches, self.grid, self.cfg.patch, self.height, self.width)

    # ----------------------------------------------------------------------- encoder

    def _encoder_tokens(self, x: torch.Tensor, mask: bool) -> torch.Tensor:
        """Frames in [0, 1] (B, T, h, W, 3) → encoder input tokens (B, T, P + N, De)."""
        tokens = self.patch_embed(self.patchify(x))  # (B, T, P, De)
        B, T, P, De = tokens.shape
        if mask and self.cfg.mask_prob_max > 0:
            prob = torch.rand(B, T, 1, device=x.device) * self.cfg.mask_prob_max  # p per image
            dropped = torch.rand(B, T, P, device=x.device) < prob  # (B, T, P)
            tokens = torch.where(dropped[..., None], self.mask_token.to(tokens.dtype), tokens)
        tokens = tokens + self.patch_pos.to(tokens.dtype)
        latents = self.latent_tokens.to(tokens.dtype).expand(B, T, -1, -1)
        if self.aligned:  # latent i starts from what patch i shows (masked patches stay masked)
            latents = latents + tokens
        return torch.cat([tokens, latents], dim=2)

    def _bottleneck(self, h: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.to_bottleneck(h[:, :, self.enc_layout.slice("latents")]))

    def encode(self, frames: torch.Tensor, mask: bool = False) -> torch.Tensor:
        """Frames (B, T, h, W, 3), uint8 or float in [0, 1] → z (B, T, N, Db) in (-1, 1).

        mask: apply MAE patch dropout (training only; inference uses p = 0).
        """
        h = self.encoder(self._encoder_tokens(to_unit(frames), mask), self.enc_layout)
        return self._bottleneck(h)

    # ----------------------------------------------------------------------- decoder

    def _decoder_tokens(self, z: torch.Tensor) -> torch.Tensor:
        B, T, N, Db = z.shape
        assert (N, Db) == (self.num_latents, self.bottleneck_dim), \
            f"expected z (B, T, {self.num_latents}, {self.bottleneck_dim}), got {tuple(z.shape)}"
        lat = self.from_bottleneck(z)
        lat = lat + self.latent_pos.to(lat.dtype)
        readout = self.readout_tokens.to(lat.dtype).expand(B, T, -1, -1)
        if self.aligned:  # read-out i starts from latent i
            readout = readout + lat
        return torch.cat([lat, readout], dim=2)

    def _pixels(self, h: torch.Tensor) -> torch.Tensor:
        return self.unpatchify(self.to_pixels(h[:, :, self.dec_layout.slice("readout")]).float())

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z (B, T, N, Db) → frames (B, T, h, W, 3), float, ≈ [0, 1]."""
        return self._pixels(self.decoder(self._decoder_tokens(z), self.dec_layout))

    # ----------------------------------------------------------------------- streaming

    def init_cache(self, batch_size: int) -> TokenizerCache:
        return TokenizerCache(self.encoder.init_cache(batch_size), self.decoder.init_cache(batch_size))

    @torch.no_grad()
    def encode_step(self, frame: torch.Tensor, cache: TokenizerCache | KVCache) -> torch.Tensor:
        """One frame (B, h, W, 3) after the cached ones → z (B, N, Db); appends it to the cache."""
        kv = cache.encoder if isinstance(cache, TokenizerCache) else cache
        tokens = self._encoder_tokens(to_unit(frame)[:, None], mask=False)
        return self._bottleneck(self.encoder(tokens, self.enc_layout, cache=kv, write=True))[:, 0]

    @torch.no_grad()
    def decode_step(self, z: torch.Tensor, cache: TokenizerCache | KVCache) -> torch.Tensor:
        """One frame's z (B, N, Db) after the cached ones → frame (B, h, W, 3); appends it."""
        kv = cache.decoder if isinstance(cache, TokenizerCache) else cache
        h = self.decoder(self._decoder_tokens(z[:, None]), self.dec_layout, cache=kv, write=True)
        return self._pixels(h)[:, 0]

    def decode_stream(self, batch_size: int, compile: bool = False) -> DecodeStream:
        """`decode_step` as one-frame passes on a ring-buffer cache (`DecodeStream`)."""
        return DecodeStream(self, batch_size, compile)

    # ----------------------------------------------------------------------- objective

    def loss(self, frames: torch.Tensor, perceptual: nn.Module | None = None,
             mask: bool = True) -> dict[str, torch.Tensor]:
        """Raw reconstruction terms of `eq:tok` for frames (B, T, h, W, 3).

        Returns {'mse'} (+ {'lpips'} when `perceptual` is given): scalar fp32 means over every
        pixel / frame, on the MAE-masked encoding when `mask`.
        """
        x = to_unit(frames)
        recon = self.decode(self.encode(x, mask=mask))
        terms = {"mse": (recon - x).square().mean()}
        if perceptual is not None:
            terms["lpips"] = perceptual(recon, x).float().mean()
        return terms

    # ----------------------------------------------------------------------- size

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    @property
    def tokens_per_frame(self) -> tuple[int, int]:
        """(encoder, decoder) tokens per frame."""
        return self.enc_layout.size, self.dec_layout.size

    def flops_per_frame(self, frames: int | None = None) -> float:
        """Forward FLOPs per frame (transformers, embeddings and read-out; multiply-add = 2)."""
        Se, Sd = self.tokens_per_frame
        P, pd = self.num_patches, self.cfg.patch ** 2 * 3
        De, Dd, Db, N = self.cfg.encoder.width, self.cfg.decoder.width, self.bottleneck_dim, self.num_latents
        linear = 2 * (P * pd * De + N * De * Db + N * Db * Dd + P * Dd * pd)
        return (self.encoder.flops_per_token(Se, frames) * Se
                + self.decoder.flops_per_token(Sd, frames) * Sd + linear)


@dataclasses.dataclass(frozen=True)
class _DecodeIO:
    """`DecodeStream`'s embedding and read-out as pure functions of a frame's z (B, N, Db) and the
    weights (`consts`): the `StreamingPass` embed / head, compiled with the decoder's layers (as
    `Tokenizer._decoder_tokens` and `_pixels`, one frame). Static fields only."""

    aligned: bool
    grid: tuple[int, int]
    patch: int
    height: int
    width: int

    def embed(self, z: torch.Tensor, consts: dict) -> torch.Tensor:
        """→ decoder tokens (B, N + P, Dd): the latents, then the read-outs (from their latent when aligned)."""
        lat = torch.nn.functional.linear(z, consts["w_in"], consts["b_in"])
        lat = lat + consts["pos"].to(lat.dtype)
        readout = consts["readout"].to(lat.dtype).expand(z.shape[0], -1, -1)
        if self.aligned:
            readout = readout + lat
        return torch.cat([lat, readout], dim=1)

    def head(self, h: torch.Tensor, z: torch.Tensor, consts: dict) -> torch.Tensor:
        """Final-normed read-outs (B, P, Dd) → frame (B, h, W, 3)."""
        patches = torch.nn.functional.linear(h, consts["w_px"], consts["b_px"])
        return unpatchify(patches[:, None].float(), self.grid, self.patch, self.height, self.width)[:, 0]


class DecodeStream:
    """`Tokenizer.decode_step` on a `dreamer4.nn.stream.StreamingPass`: one frame of a fixed batch per
    call, ring-buffer KV cache, and only the read-out tokens computed in the last layer (in a `time` last
    layer the latents' slots are never read); the embedding and read-out run inside the pass
    (`_DecodeIO`: compiled with it). Equal to `decode_step` up to float summation order. Parameters are
    read at every call."""

    def __init__(self, tokenizer: Tokenizer, batch_size: int, compile: bool = False):
        self.tokenizer, self.batch_size = tokenizer, batch_size
        p = tokenizer.latent_pos
        io = _DecodeIO(tokenizer.aligned, tuple(tokenizer.grid), tokenizer.cfg.patch, tokenizer.height,
                       tokenizer.width)
        self.pass_ = StreamingPass(tokenizer.decoder, tokenizer.dec_layout, batch_size,
                                   tokenizer.dec_layout.slice("readout"), p.device, p.dtype, compile,
                                   embed=io.embed, head=io.head)

    def reset(self) -> None:
        self.pass_.reset()

    def __call__(self, z: torch.Tensor, output: bool = True) -> torch.Tensor | None:
        """One frame's z (B, N, Db) after the ones before → frame (B, h, W, 3) (None: `output=False`
        only feeds the cache, e.g. context frames)."""
        tok = self.tokenizer
        if z.shape != (self.batch_size, tok.num_latents, tok.bottleneck_dim):
            raise ValueError(f"z must be (B={self.batch_size}, N={tok.num_latents}, Db={tok.bottleneck_dim}), "
                             f"got {tuple(z.shape)}")
        consts = {"w_in": tok.from_bottleneck.weight, "b_in": tok.from_bottleneck.bias, "pos": tok.latent_pos,
                  "readout": tok.readout_tokens, "w_px": tok.to_pixels.weight, "b_px": tok.to_pixels.bias}
        return self.pass_(z, write=True, output=output, consts=consts)
