"""A play-through as a deterministic frame machine: start context + noise seed + K + actions → frames.

`PlaySession` holds what play changes: the interactive sampler (with its stream decoder), the real
Crafter game beside it, and the event log since the stream's start. The server drives it from its
generator thread; `replay` drives it from a log; both go through the same methods, so a replayed log
gives the live session's frames bit for bit (same machine, torch build and thread count).

Start contexts need no dataset: a start is (world seed, domain) → the deterministic env is reset on
that seed, the scripted contractor (`dreamer4.data.contractor`, seeded with the same seed) plays
`prefix` steps, and the last C − 1 of those real frames, with the actions that led to them, are
encoded by the tokenizer (`train.encode.encode_frames`, the path training latents take) and prefill
the model. The real game continues from exactly that state. Starts are cached (an env snapshot is a
~10 ms deepcopy; world generation is pure Python and takes 1–4 s), so restarting one is instant.

Notable choices
- The generation noise of a start comes from one `torch.Generator` seeded by (noise seed, world
  seed): restarting a start replays its noise, so two actions from one start differ only by the
  action (the browser test's "move differs from noop under the same noise").
- Changing K mid-stream re-prefills a fresh sampler with the window of the last C − 1 generated
  latents and their actions (one write pass). It uses only the sampler's public `reset`, so it does
  not depend on how the sampler keeps its cache.
- The frame shown at step 0 is the last real context frame (nothing is generated yet).
- Frame hashes: sha256 of the model frame's uint8 RGB bytes, first 16 hex digits.
"""

from __future__ import annotations

import copy
import hashlib
import inspect
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import torch

from dreamer4.envs.crafter import ACTION_NAMES, DOMAINS, CrafterEnv
from dreamer4.play.protocol import KS, MAX_SEED
from dreamer4.sampling import InteractiveSampler, StreamDecoder
from dreamer4.world_model import WorldModel


# The streaming fast path (`sampling.fast`) takes `compile` (None: torch.compile at batch 1); a sampler
# without that option is driven with its defaults.
_COMPILE_OPTION = "compile" in inspect.signature(InteractiveSampler).parameters


class PlayError(ValueError):
    """Play cannot go on as asked (bad flag, unusable model, bad log); the text is one line."""


def frame_hash(frame: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(frame).tobytes()).hexdigest()[:16]


def valid_ks(model: WorldModel) -> tuple[int, ...]:
    """The K selector's values this model accepts (K must divide K_max)."""
    return tuple(k for k in KS if model.cfg.objective.k_max % k == 0)


def model_identity(model: WorldModel) -> dict:
    """What a log records of the model, and what replay checks: per part config hash, steps, sha256."""
    return {"name": model.name, "source": model.source,
            **{part: {k: card.get(k) for k in ("config_hash", "steps", "sha256")}
               for part, card in model.cards.items()}}


@dataclass
class Start:
    """A start context (module docstring); never mutated (the env is copied per use)."""

    seed: int
    domain: str
    env: CrafterEnv  # the real game after the contractor prefix
    frames: np.ndarray  # (T, H, W, 3) uint8: the last T real frames
    actions: list  # the action that led to each frame (None: the reset frame)
    latents: torch.Tensor  # (1, T, N_b, D_b)


class StartContexts:
    """(world seed, domain) → `Start`, computed once and kept in a small LRU cache."""

    def __init__(self, model: WorldModel, prefix: int = 32, size: int = 8):
        if prefix < 0:
            raise PlayError(f"--prefix={prefix} must be ≥ 0 contractor steps")
        self.model, self.prefix, self.size = model, prefix, size
        self.frames = model.dynamics.context - 1  # C − 1 past frames fit beside the one generated
        self._cache: OrderedDict[tuple[int, str], Start] = OrderedDict()

    def cached(self, seed: int, domain: str) -> bool:
        return (seed, domain) in self._cache

    def get(self, seed: int, domain: str) -> Start:
        key = (seed, domain)
        if key not in self._cache:
            self._cache[key] = self._make(seed, domain)
            while len(self._cache) > self.size:
                self._cache.popitem(last=False)
        self._cache.move_to_end(key)
        return self._cache[key]

    def _make(self, seed: int, domain: str) -> Start:
        from dreamer4.data.contractor import Contractor
        from dreamer4.train.encode import encode_frames

        cfg = self.model.cfg
        env = CrafterEnv(seed, domain=domain, worldgen_shift=cfg.env.worldgen_shift,
                         size=cfg.tokenizer.image_size)
        frames, actions = [env.reset()], [None]
        contractor = Contractor(cfg.contractor, seed)
        for _ in range(self.prefix):
            a = int(contractor.act(env))
            obs, _, done, _ = env.step(a)
            frames.append(obs)
            actions.append(a)
            if done:
                break
        frames, actions = np.stack(frames[-self.frames:]), actions[-self.frames:]
        latents = torch.from_numpy(encode_frames(self.model.tokenizer, frames))[None]
        return Start(seed, domain, env, frames, actions, latents)


@dataclass
class Frame:
    """One shown frame: the model's, the real game's (None once the real game is over) and their step."""

    start: int  # how many starts this session has begun (a new start restarts t at 0)
    t: int  # generated steps since the start (0: the start's last context frame)
    seed: int
    domain: str
    k: int
    action: int | None  # the action that led to this frame (None at t = 0)
    context: int  # past frames the model attends to
    model: np.ndarray  # (H, W, 3) uint8
    real: np.ndarray | None
    hash: str


def _context_tensors(actions: list) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-frame actions (None = unlabeled) → (1, T) int64 actions and (1, T) bool label mask."""
    a = torch.tensor([[0 if x is None else x for x in actions]], dtype=torch.long)
    return a, torch.tensor([[x is not None for x in actions]])


class PlaySession:
    """The deterministic frame machine (module docstring). Not thread-safe: one thread drives it."""

    def __init__(self, model: WorldModel, k: int = 4, seed: int = 0, domain: str = "overworld",
                 prefix: int = 32, noise_seed: int = 0, starts: StartContexts | None = None,
                 compile: bool | None = None):
        if model.dynamics.space.name != "crafter":
            raise PlayError(f"play needs a Crafter world model; {model.source} has the "
                            f"{model.dynamics.space.name!r} action space")
        self.model = model
        self.ks = valid_ks(model)
        self._check(k=k, seed=seed, domain=domain, noise_seed=noise_seed)
        self.k, self.noise_seed, self.first_seed, self.domain = k, noise_seed, seed, domain
        self.starts = starts if starts is not None else StartContexts(model, prefix)
        if self.starts.model is not model:
            raise PlayError("the start-context cache belongs to another model")
        self.prefix = self.starts.prefix
        self.compile = compile
        options = {"compile": compile} if _COMPILE_OPTION and compile is not None else {}
        self.decoder = StreamDecoder(model.tokenizer, **options)
        self._options = options
        self._samplers: dict[int, InteractiveSampler] = {}  # one per K: a compiled stream is built once
        self.sampler = self._sampler(k)
        self._stepped: set[int] = set()
        self.window: deque = deque(maxlen=self.starts.frames)  # (latent (1, 1, N_b, D_b), action)
        self.start: Start | None = None
        self.started = 0
        self.t = 0
        self.env: CrafterEnv | None = None
        self.real_done = False
        self.events: list[dict] = []  # since the current stream's start (a reset or the first start)
        self.listeners: list[Callable[[dict], None]] = []

    # ----------------------------------------------------------------- checks

    def _check(self, k=None, seed=None, domain=None, noise_seed=None) -> None:
        if k is not None and (self.model.cfg.objective.k_max % k or k < 1):
            raise PlayError(f"K={k} must divide K_max={self.model.cfg.objective.k_max}")
        for name, v in (("seed", seed), ("noise seed", noise_seed)):
            if v is not None and not 0 <= v <= MAX_SEED:
                raise PlayError(f"{name} {v} must lie in [0, {MAX_SEED}]")
        if domain is not None and domain not in DOMAINS:
            raise PlayError(f"domain {domain!r} is not one of {', '.join(DOMAINS)}")

    @property
    def seed(self) -> int:
        return self.start.seed if self.start is not None else self.first_seed

    def _sampler(self, k: int) -> InteractiveSampler:
        if k not in self._samplers:
            cfg = self.model.cfg
            self._samplers[k] = InteractiveSampler(self.model.dynamics, cfg.objective, cfg.sampling,
                                                   decode=self.decoder, steps=k, **self._options)
        return self._samplers[k]

    @property
    def warm(self) -> bool:
        """Whether this K has generated a frame yet (the first may compile the streaming pass)."""
        return self.k in self._stepped

    def _log(self, event: dict) -> None:
        self.events.append(event)
        for listener in self.listeners:
            listener(event)

    # ----------------------------------------------------------------- controls

    def reset(self, seed: int | None = None, domain: str | None = None) -> Frame:
        """Begin a start context: `seed` (default: the next world seed after the current one; the
        first start uses the session's seed) in `domain` (default: the current one)."""
        if seed is None:
            seed = self.first_seed if self.start is None else (self.start.seed + 1) % (MAX_SEED + 1)
        domain = self.domain if domain is None else domain
        self._check(seed=seed, domain=domain)
        start = self.starts.get(seed, domain)
        self.start, self.domain = start, domain
        self.started += 1
        self.t = 0
        self.env = copy.deepcopy(start.env)
        self.real_done = False
        # One generator per start, seeded by (noise seed, world seed): a restart replays the noise.
        self.generator = torch.Generator().manual_seed(self.noise_seed * (MAX_SEED + 1) + seed)
        self.window.clear()
        self.window.extend((start.latents[:, i:i + 1], a) for i, a in enumerate(start.actions))
        self._prefill()
        self.events = []
        self._log({"event": "reset", "seed": seed, "domain": domain, "k": self.k})
        shown = start.frames[-1]
        return self._frame(None, shown, shown.copy())

    def restart(self) -> Frame:
        """The current start context again (same world, same noise)."""
        return self.reset(self.seed, self.domain)

    def set_k(self, k: int) -> None:
        """Sample with K steps from now on (module docstring: re-prefill from the window)."""
        self._check(k=k)
        if k == self.k:
            return
        self.k = k
        self.sampler = self._sampler(k)
        if self.start is not None:
            self._prefill()
        self._log({"event": "k", "k": k})

    def _prefill(self) -> None:
        latents = torch.cat([z for z, _ in self.window], dim=1)
        action, mask = _context_tensors([a for _, a in self.window])
        self.sampler.reset(1, context=latents, context_action=action, context_mask=mask, generator=self.generator)

    # ----------------------------------------------------------------- stepping

    def step(self, action: int) -> Frame:
        """One generated frame under `action` (a Crafter action id), and one real-game step."""
        if self.start is None:
            raise RuntimeError("call reset() before step()")
        if isinstance(action, bool) or not isinstance(action, int) or not 0 <= action < len(ACTION_NAMES):
            raise PlayError(f"action {action!r} is not a Crafter action id in [0, {len(ACTION_NAMES) - 1}]")
        z = self.sampler.step(action, self.generator)  # (1, 1, N_b, D_b)
        self._stepped.add(self.k)
        pixels = self.sampler.decode(z)[0, 0]  # (H, W, 3) float ≈ [0, 1]
        model = (pixels.clamp(0, 1) * 255).round().to(torch.uint8).numpy()
        self.window.append((z, action))
        real = None
        if not self.real_done:
            real, _, done, _ = self.env.step(action)
            self.real_done = bool(done)
        self.t += 1
        frame = self._frame(action, model, real)
        self._log({"event": "step", "t": self.t, "action": action, "hash": frame.hash})
        return frame

    def _frame(self, action, model: np.ndarray, real: np.ndarray | None) -> Frame:
        return Frame(start=self.started, t=self.t, seed=self.start.seed, domain=self.domain, k=self.k,
                     action=action, context=len(self.window),
                     model=model, real=real, hash=frame_hash(model))


def replay(session: PlaySession, events: list[dict]) -> Iterator[tuple[dict, Frame | None]]:
    """Drive `session` by logged events (`record.read_log`); yields (event, frame) per event (frame is
    None for a K change). Unknown events raise `PlayError`."""
    for i, ev in enumerate(events):
        kind = ev.get("event")
        if kind == "reset":
            session.set_k(int(ev["k"]))
            yield ev, session.reset(int(ev["seed"]), str(ev["domain"]))
        elif kind == "k":
            session.set_k(int(ev["k"]))
            yield ev, None
        elif kind == "step":
            yield ev, session.step(int(ev["action"]))
        else:
            raise PlayError(f"log event {i + 1} has unknown kind {kind!r}; expected reset, k or step")
