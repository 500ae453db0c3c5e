"""Loader throughput at the small profile's batch shape (B=16, T1=16 / T2=32, 64×64 RGB).

The data is synthetic but laid out like a real small-profile dataset (1000-step episodes in
RAM as one uint8 array, 22 event columns); gather speed does not depend on pixel content.
A training step at the small profile takes ~0.1–1 s, so a batch must cost well under 10 ms:
each benchmark asserts that bound. Run: `make bench` or
`.venv/bin/python -m pytest benchmarks/test_bench_loader.py --benchmark-only`.
"""

import dataclasses
import itertools
import time

import numpy as np
import pytest

from dreamer4.config_load import load_config
from dreamer4.data.episodes import Episode, write_dataset
from dreamer4.data.loader import SequenceLoader

EPISODES, STEPS = 16, 1000  # ≈ 200 MB of frames in RAM
BUDGET_S = 0.010


def synthetic_episode(i: int, names: tuple[str, ...]) -> Episode:
    rng = np.random.default_rng(i)
    n = STEPS + 1
    tiles = rng.integers(0, 256, (16, 7, 7, 3), dtype=np.uint8)  # Crafter-like: 7×7 px tiles
    grid = rng.integers(0, 16, (n // 50 + 1, 9, 9))
    image = tiles[grid].transpose(0, 1, 3, 2, 4, 5).reshape(-1, 63, 63, 3)
    image = np.pad(image, ((0, 0), (0, 1), (0, 1), (0, 0)))[np.arange(n) // 50]
    events = rng.random((n, len(names))) < 0.002
    events[0] = False
    return Episode(image=image, action=np.concatenate([[0], rng.integers(0, 17, STEPS)]),
                   reward=events.sum(1).astype(np.float32), done=np.zeros(n, bool),
                   discount=np.ones(n, np.float32), events=events,
                   achievements=np.cumsum(events, 0).astype(np.int32), inventory=np.zeros((n, 0), np.int32),
                   event_names=names, inventory_names=(), domain="overworld", seed=i)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    import crafter

    names = tuple(crafter.constants.achievements)
    root = tmp_path_factory.mktemp("bench") / "ds"
    return write_dataset(root, (synthetic_episode(i, names) for i in range(EPISODES)),
                         ["train"] * EPISODES, identity={"synthetic": True})


def _run(benchmark, loader, T):
    counter = itertools.count()
    batch = benchmark(lambda: loader.batch(next(counter)))
    assert batch["image"].shape[:2] == (loader.cfg.batch_size, T)
    median = benchmark.stats.stats.median  # the median: a shared machine's stalls skew the mean
    benchmark.extra_info["seq_per_s"] = loader.cfg.batch_size / median
    benchmark.extra_info["frames_per_s"] = loader.cfg.batch_size * T / median
    assert median < BUDGET_S, f"a batch takes {median * 1e3:.2f} ms, over the {BUDGET_S * 1e3:.0f} ms budget"


@pytest.mark.parametrize("schedule", ["alternating", "long"], ids=["T1", "T2"])
def test_bench_loader_uniform(benchmark, dataset, schedule):
    cfg = dataclasses.replace(load_config("small").loader, long_every=0, length_schedule=schedule)
    loader = SequenceLoader(dataset, cfg)
    _run(benchmark, loader, cfg.long_seq_len if schedule == "long" else cfg.seq_len)


def test_bench_loader_agent_mixture(benchmark, dataset):
    """The agent-phase mixture: 50% relevant windows, labels on the first 10% of frames."""
    cfg = dataclasses.replace(load_config("small").loader, long_every=0, relevant_frac=0.5,
                              action_label_frac=0.1)
    _run(benchmark, SequenceLoader(dataset, cfg), cfg.seq_len)


def test_bench_loader_startup(benchmark, dataset):
    """Reading + verifying + unpacking the episodes into RAM (once per training run)."""
    cfg = load_config("small").loader
    t0 = time.perf_counter()
    loader = benchmark.pedantic(lambda: SequenceLoader(dataset, cfg), rounds=1, iterations=1)
    benchmark.extra_info["frames_per_s"] = loader.frames / (time.perf_counter() - t0)
