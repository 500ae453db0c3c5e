"""A tiny random world model for the play tests and the browser check (no data, no runs needed).

Not a model to play: its frames are noise. It exercises every code path of play in milliseconds.

The smoke profile's tokenizer and dynamics with seeded random weights. The dynamics output layer and
the tokenizer's pixel head start at zero, which would make every action give the same flat frame, so
those weights are redrawn at a scale where actions visibly change the output.
"""

from __future__ import annotations

import functools

import torch

from dreamer4.config_load import load_config
from dreamer4.play.session import StartContexts
from dreamer4.world_model import WorldModel, _build, _frozen


def tiny_world_model(seed: int = 0) -> WorldModel:
    """Memoized: tests share one model (inference never changes it) and so one start cache."""
    return _tiny(int(seed))


@functools.lru_cache(maxsize=None)
def _tiny(seed: int) -> WorldModel:
    cfg = load_config("smoke")
    torch.manual_seed(seed)
    tokenizer, dynamics = _build(cfg, "tokenizer"), _build(cfg, "dynamics")
    with torch.no_grad():
        for p in dynamics.parameters():
            p.normal_(0, 0.3)
        for p in tokenizer.to_pixels.parameters():
            p.normal_(0, 0.3)
    cards = {part: {"kind": part, "config_hash": f"random-{seed}", "steps": 0} for part in ("tokenizer", "dynamics")}
    return WorldModel(cfg=cfg, tokenizer=_frozen(tokenizer, "cpu"), dynamics=_frozen(dynamics, "cpu"),
                      cards=cards, source=f"tiny-random:{seed}")


@functools.lru_cache(maxsize=None)
def _starts(seed: int, prefix: int) -> StartContexts:
    """The start-context cache of `tiny_world_model(seed)`, shared by every test in the process: world
    generation (1–6 s a world) is what a play test spends most of its time on."""
    return StartContexts(tiny_world_model(seed), prefix=prefix, size=16)


def tiny_starts(seed: int = 0, prefix: int = 4) -> StartContexts:
    return _starts(int(seed), int(prefix))
