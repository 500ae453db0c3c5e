"""SequenceLoader: layout, content, determinism, and measured statistics vs the config.

Statistics are checked within 4.5 binomial standard errors (a false alarm about 1 in 10^5)."""

import dataclasses

import numpy as np
import pytest
import torch

from dreamer4.config import LoaderConfig
from dreamer4.errors import ConfigError
from dreamer4.data.episodes import DatasetError, Episode, write_dataset
from dreamer4.data.loader import SequenceLoader, labeled_prefix, stochastic_round, window_coverage

NAMES = ("collect_wood", "place_table", "collect_stone", "eat_cow")
N_EPISODES = 24


def fake_episode(i: int, length: int, domain: str, events_at=()) -> Episode:
    """Pixel (0, 0) encodes (episode, frame) so tests can check what a batch holds."""
    n = length + 1
    image = np.zeros((n, 8, 8, 3), np.uint8)
    image[:, 0, 0, 0] = i
    image[:, 0, 0, 1] = np.arange(n) % 256
    image[:, 0, 0, 2] = np.arange(n) // 256
    events = np.zeros((n, len(NAMES)), bool)
    for t, name in events_at:
        events[t, NAMES.index(name)] = True
    action = (np.arange(n) * 7 + i) % 17
    action[0] = 0
    return Episode(image=image, action=action, reward=events.sum(1).astype(np.float32),
                   done=np.arange(n) == length, discount=np.ones(n, np.float32), events=events,
                   achievements=np.cumsum(events, 0).astype(np.int32), inventory=np.zeros((n, 0), np.int32),
                   event_names=NAMES, inventory_names=(), domain=domain, seed=i)


def episode_spec(i):
    length = 20 + (i * 7) % 30
    events = []
    if i % 3 == 0:
        events.append((5 + i % 7, "collect_wood"))
    if i % 4 == 1:
        events.append((length - 1, "place_table"))  # near the end
    if i == 7:
        events.append((1, "eat_cow"))  # the first transition
    return length, events


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("loader") / "ds"
    eps, splits = [], []
    for i in range(N_EPISODES):
        length, events = episode_spec(i)
        # Dataset order is (index per domain, domain): alternate domains so the order is i.
        eps.append(fake_episode(i, length, "overworld" if i % 2 == 0 else "nether", events))
        splits.append("holdout" if i % 6 == 5 else "train")
    return write_dataset(root, eps, splits, identity={"synthetic": True})


def cfg(**kw):
    base = dict(batch_size=8, seq_len=6, long_seq_len=12, long_every=0, single_image_frac=0.0,
                relevant_frac=0.0, seed=0)
    base.update(kw)
    return LoaderConfig(**base)


def within(p_hat, p, n, z=4.5):
    se = np.sqrt(max(p * (1 - p), 1e-12) / n)
    assert abs(p_hat - p) <= z * se + 1e-9, f"measured {p_hat:.4f}, configured {p:.4f} (n={n}, se={se:.4f})"


def ep_id(batch):
    return batch["image"][:, :, 0, 0, 0].long()


# --------------------------------------------------------------------------- layout


def test_keys_shapes_dtypes(ds):
    loader = SequenceLoader(ds, cfg(relevant_frac=0.5, single_image_frac=0.5))
    b = loader.batch(0)
    B, T, E = 8, 6, len(NAMES)
    expect = {
        "image": ((B, T, 8, 8, 3), torch.uint8), "action": ((B, T), torch.int64),
        "action_mask": ((B, T), torch.bool), "reward": ((B, T), torch.float32),
        "done": ((B, T), torch.bool), "terminal": ((B, T), torch.bool), "events": ((B, T, E), torch.bool),
        "task": ((B,), torch.int64),
        "task_reward": ((B, T), torch.float32), "relevant": ((B,), torch.bool),
        "single_image": ((B,), torch.bool), "episode": ((B,), torch.int64), "start": ((B,), torch.int64),
        "coverage": ((B, T), torch.int64), "health_change": ((B, T), torch.float32),
        "mixture_weight": ((B,), torch.float32),
    }
    assert set(b) == set(expect) and loader.action_space.name == "crafter"  # one integer action
    for k, (shape, dtype) in expect.items():
        assert tuple(b[k].shape) == shape and b[k].dtype == dtype, k


def test_windows_hold_the_right_frames(ds):
    loader = SequenceLoader(ds, cfg(relevant_frac=0.5, single_image_frac=0.3, long_every=3))
    train = ds.select("train")
    for i in range(60):
        b = loader.batch(i)
        T = b["image"].shape[1]
        for j in range(8):
            info = loader.episodes[int(b["episode"][j])]
            assert info.split == "train" and info == train[int(b["episode"][j])]
            start = int(b["start"][j])
            assert 0 <= start and start + T <= info.frames, "window crosses the episode end"
            assert (ep_id(b)[j] == info.seed).all()  # fake episode i has seed i
            frames = b["image"][j, :, 0, 0, 1].long() + 256 * b["image"][j, :, 0, 0, 2].long()
            assert frames.tolist() == list(range(start, start + T))
            ep = ds.read(info)
            np.testing.assert_array_equal(b["events"][j].numpy(), ep.events[start:start + T])
            np.testing.assert_array_equal(b["reward"][j].numpy(), ep.reward[start:start + T])
            np.testing.assert_array_equal(b["done"][j].numpy(), ep.done[start:start + T])
            labeled = b["action_mask"][j].numpy()
            np.testing.assert_array_equal(b["action"][j].numpy()[labeled], ep.action[start:start + T][labeled])


def test_coverage_counts_the_windows_that_hold_each_frame(ds):
    loader = SequenceLoader(ds, cfg(relevant_frac=0.5, long_every=3))
    for i in range(20):
        b = loader.batch(i)
        T = b["coverage"].shape[1]
        for j in range(8):
            n, start = loader.episodes[int(b["episode"][j])].frames, int(b["start"][j])
            brute = [sum(s <= f < s + T for s in range(n - T + 1)) for f in range(start, start + T)]
            assert b["coverage"][j].tolist() == brute
    assert window_coverage(np.arange(5), np.full(5, 5), 5).tolist() == [1] * 5  # one window: every frame once
    assert window_coverage(np.array([0, 3, 9]), np.full(3, 10), 4).tolist() == [1, 4, 1]


def test_end_items_hold_episode_ends_and_coverage_keeps_the_weights_unbiased(ds):
    """`end_frac`: that share of the non-single uniform items (those the continuation head reads) holds the
    last T frames of an episode, and T / coverage (the head's `step` weight) stays an importance weight over
    them: every train frame's expected total weight per item is the same, as under uniform windows — while
    the last frames are drawn far more often."""
    T, B, batches = 6, 16, 3000
    frames = {}  # per end_frac: total weight and draws per train frame, which frames are last
    for rho in (0.0, 0.5):
        loader = SequenceLoader(ds, cfg(batch_size=B, seq_len=T, single_image_frac=0.25, end_frac=rho))
        n_ep = loader.ep_frames
        total = np.zeros(int(n_ep.sum()))
        draws = np.zeros_like(total)
        items = 0
        for i in range(batches):
            b = loader.batch(i)
            keep = ~b["single_image"].numpy()
            items += int(keep.sum())
            g = (loader.ep_start[b["episode"].numpy()] + b["start"].numpy())[keep][:, None] + np.arange(T)
            np.add.at(total, g, T / b["coverage"].double().numpy()[keep])
            np.add.at(draws, g, 1.0)
            if rho == 0.0:
                assert b["coverage"].dtype == torch.int64  # the uniform path is the one as before
            else:
                uni = ~b["single_image"]
                ends = (b["start"] + T == torch.as_tensor(n_ep)[b["episode"]]) & uni
                assert ends.sum() >= 1  # stochastic_round(12 × 0.5) = 6 of the 12 non-single items
        last = np.zeros_like(total, bool)
        last[loader.ep_start[1:] - 1] = True  # every episode's final frame
        frames[rho] = (total, draws, last)
        # each frame's weight per item has expectation T / W for W uniform windows: equal for all frames
        per_frame = total / items
        expect = T / loader.windows(T).total
        assert abs(per_frame.mean() / expect - 1) < 0.02
        # relative spread across frames: Monte-Carlo noise only (grouped in 8 blocks to average it down)
        blocks = np.array_split(per_frame, 8)
        assert max(abs(b_.mean() / expect - 1) for b_ in blocks) < 0.1, rho
    (_, d0, last), (_, d5, _) = frames[0.0], frames[0.5]
    assert d5[last].sum() > 10 * d0[last].sum()  # ends reach the loss ≈ 15× as often here (short episodes)


def test_end_fractions_out_of_range_are_one_line_errors():
    from dreamer4.config_load import load_config

    with pytest.raises(ConfigError, match=r"^loader.end_frac=1.5 must lie in \[0, 1\]$"):
        load_config("smoke", overrides=["loader.end_frac=1.5"])
    with pytest.raises(ConfigError, match=r"agent.extra_end_frac=-0.1 must lie in \[0, 1\]"):
        load_config("smoke", overrides=["agent.extra_end_frac=-0.1"])


def test_reset_frame_action_is_masked(ds):
    loader = SequenceLoader(ds, cfg(batch_size=64))
    seen = 0
    for i in range(20):
        b = loader.batch(i)
        first = b["start"] == 0
        seen += int(first.sum())
        assert not b["action_mask"][first, 0].any()
        assert b["action_mask"][:, 1:].all()  # all labels kept by default
    assert seen > 0


def test_holdout_split_and_domains(ds):
    loader = SequenceLoader(ds, cfg(), split="holdout")
    assert [e.seed for e in loader.episodes] == [5, 11, 17, 23]
    ids = torch.cat([ep_id(loader.batch(i))[:, 0] for i in range(30)])
    assert set(ids.tolist()) <= {5, 11, 17, 23}
    nether = SequenceLoader(ds, cfg(), split="train", domains=["nether"])
    assert {e.domain for e in nether.episodes} == {"nether"}
    with pytest.raises(DatasetError, match="no 'holdout' episodes in domains"):
        SequenceLoader(ds, cfg(), split="holdout", domains=["overworld"])  # 5, 11, ... are odd


# --------------------------------------------------------------------------- determinism


def test_deterministic_and_random_access(ds):
    a = SequenceLoader(ds, cfg(relevant_frac=0.5, single_image_frac=0.3, long_every=2))
    b = SequenceLoader(ds, cfg(relevant_frac=0.5, single_image_frac=0.3, long_every=2))
    stream = list(a.iterate(0, 6))
    for i, batch in enumerate(stream):
        other = b.batch(i)
        for k in batch:
            assert torch.equal(batch[k], other[k]), (i, k)
    resumed = next(b.iterate(4))
    assert all(torch.equal(resumed[k], stream[4][k]) for k in resumed)
    c = SequenceLoader(ds, cfg(relevant_frac=0.5, single_image_frac=0.3, long_every=2, seed=1))
    r1 = SequenceLoader(ds, cfg(relevant_frac=0.5, single_image_frac=0.3, long_every=2), rank=1)
    assert not torch.equal(c.batch(0)["start"], stream[0]["start"])
    assert not torch.equal(r1.batch(0)["start"], stream[0]["start"])


# --------------------------------------------------------------------------- statistics


def test_uniform_windows(ds):
    """Each episode is drawn in proportion to its number of valid windows."""
    loader = SequenceLoader(ds, cfg(batch_size=256))
    counts = np.zeros(len(loader.episodes))
    for i in range(40):
        np.add.at(counts, loader.batch(i)["episode"].numpy(), 1)
    n = counts.sum()
    windows = np.array([e.frames - 6 + 1 for e in loader.episodes], float)
    for c, w in zip(counts, windows / windows.sum()):
        within(c / n, w, n)


def test_relevant_mixture(ds):
    loader = SequenceLoader(ds, cfg(batch_size=10, relevant_frac=0.35))
    n_rel, n_items = 0, 0
    for i in range(400):
        b = loader.batch(i)
        rel = b["relevant"]
        k = int(rel.sum())
        assert k in (3, 4), "stochastic rounding keeps counts at floor/ceil of B·frac"
        assert rel[:k].all() and not rel[k:].any(), "relevant items come first"
        n_rel, n_items = n_rel + k, n_items + 10
        # A relevant item's window contains its task's event at a position ≥ 1 (with the frame before).
        hit = b["task_reward"][rel][:, 1:].sum(1)
        assert (hit >= 1).all()
        for j in np.flatnonzero(rel.numpy()):
            col = NAMES.index(loader.tasks[int(b["task"][j])])
            assert b["events"][j, 1:, col].any()
    within(n_rel / n_items, 0.35, n_items)


def test_relevant_task_subset_and_first_transition(ds):
    loader = SequenceLoader(ds, cfg(batch_size=32, relevant_frac=1.0, tasks=["eat_cow"]))
    assert loader.tasks == ("eat_cow",)
    for i in range(10):
        b = loader.batch(i)
        assert (ep_id(b)[:, 0] == 7).all()  # only episode 7 has eat_cow, at frame 1
        assert (b["start"] == 0).all()  # the only window holding frames 0 and 1
        assert (b["task"] == 0).all() and (b["task_reward"][:, 1] == 1).all()


def test_relevant_occurrences_uniform(ds):
    """Relevant items are uniform over event occurrences: count per task ∝ its occurrences."""
    loader = SequenceLoader(ds, cfg(batch_size=128, relevant_frac=1.0))
    counts = np.zeros(len(NAMES))
    for i in range(30):
        np.add.at(counts, loader.batch(i)["task"].numpy(), 1)
    occ = np.zeros(len(NAMES))
    for e in loader.episodes:
        for t, name in episode_spec(e.seed)[1]:
            occ[NAMES.index(name)] += 1  # every occurrence here has a valid T=6 window
    n = counts.sum()
    for c, p in zip(counts, occ / occ.sum()):
        within(c / n, p, n)


def _relevant_prob_by_hand(loader, T):
    """P(relevant sampler draws (global start s, task k)) from the episode specs alone: an occurrence
    (frame n, task k) uniform among those with a window of T frames holding frames n-1 and n, then the
    window uniform among those."""
    occ = []  # (global starts of its windows, task)
    for e, info in enumerate(loader.episodes):
        length, events = episode_spec(info.seed)
        frames = length + 1
        for n, name in events:
            starts = [s for s in range(frames - T + 1) if s <= n - 1 and n <= s + T - 1]
            if starts and name in loader.tasks:
                occ.append(([int(loader.ep_start[e]) + s for s in starts], loader.tasks.index(name)))
    p = np.zeros((int(loader.ep_start[-1]), len(loader.tasks)))
    for starts, k in occ:
        for s in starts:
            p[s, k] += 1 / (len(occ) * len(starts))
    return p


def test_relevant_prob_is_the_relevant_samplers_law(ds):
    """`relevant_prob` against the sampler's definition computed by hand from the episodes, at every
    (window start, task), and against the sampler itself (draw frequencies)."""
    loader = SequenceLoader(ds, cfg(batch_size=64, relevant_frac=1.0))
    T = 6
    exact = _relevant_prob_by_hand(loader, T)
    starts, tasks = np.meshgrid(np.arange(exact.shape[0]), np.arange(exact.shape[1]), indexing="ij")
    got = loader.windows(T).relevant_prob(starts.ravel(), tasks.ravel()).reshape(exact.shape)
    np.testing.assert_allclose(got, exact, atol=1e-12)
    assert abs(exact.sum() - 1) < 1e-9
    counts = np.zeros_like(exact)
    for i in range(200):
        b = loader.batch(i)
        g = loader.ep_start[b["episode"].numpy()] + b["start"].numpy()
        np.add.at(counts, (g, b["task"].numpy()), 1)
    n = counts.sum()
    hot = exact > 0.02  # cells drawn often enough for a binomial check
    for c, q in zip(counts[hot], exact[hot]):
        within(c / n, q, n)
    assert counts[exact == 0].sum() == 0


def test_mixture_weight_gives_the_uniform_samplers_event_rate(ds):
    """`reward_items: weighted`: the weighted mean of an item's task-event indicator over the mixture's
    temporal items is the rate under uniform windows with a uniform task (computed by enumeration),
    while the unweighted mixture overstates it several-fold."""
    T, B = 6, 16
    loader = SequenceLoader(ds, cfg(batch_size=B, seq_len=T, relevant_frac=0.5, single_image_frac=0.25))
    w_ = loader.windows(T)
    uniform = []  # the task-event indicator of every (window, task), each equally likely under the uniform sampler
    for e in range(len(loader.episodes)):
        for s in range(int(loader.ep_frames[e]) - T + 1):
            ev = loader.events[int(loader.ep_start[e]) + s + 1: int(loader.ep_start[e]) + s + T]  # transitions 1..T-1
            uniform += [bool(ev[:, loader._task_cols[k]].any()) for k in range(len(loader.tasks))]
    assert len(uniform) == w_.total * len(loader.tasks)
    target = float(np.mean(uniform))
    num = den = plain = items = 0.0
    for i in range(1500):
        b = loader.batch(i)
        keep = ~b["single_image"].numpy()
        hit = b["task_reward"][:, 1:].sum(1).numpy()[keep] > 0
        w = b["mixture_weight"].double().numpy()[keep]
        assert (w > 0).all() and b["mixture_weight"].dtype == torch.float32
        num, den, plain, items = num + (w * hit).sum(), den + w.sum(), plain + hit.sum(), items + keep.sum()
    assert abs(num / den / target - 1) < 0.1, (num / den, target)
    assert plain / items > 10 * target  # what `reward_items: all` teaches (×28 on these episodes)
    # no relevant items: every weight is 1 (the uniform sampler is its own mixture)
    assert (SequenceLoader(ds, cfg(relevant_frac=0.0)).batch(0)["mixture_weight"] == 1).all()


def test_single_image_share(ds):
    loader = SequenceLoader(ds, cfg(batch_size=16, relevant_frac=0.25, single_image_frac=0.3))
    flagged, uniform = 0, 0
    for i in range(400):
        b = loader.batch(i)
        single, rel = b["single_image"], b["relevant"]
        assert not (single & rel).any(), "relevant items are never single images"
        k = int(single.sum())
        assert single[16 - k:].all(), "single images come last"
        flagged, uniform = flagged + k, uniform + int((~rel).sum())
    within(flagged / uniform, 0.3, uniform)


def test_stochastic_rounding_at_batch_one(ds):
    loader = SequenceLoader(ds, cfg(batch_size=1, single_image_frac=0.3))
    share = np.mean([bool(loader.batch(i)["single_image"][0]) for i in range(2000)])
    within(share, 0.3, 2000)
    rng = np.random.default_rng(0)
    assert np.mean([stochastic_round(2.25, rng) for _ in range(4000)]) == pytest.approx(2.25, abs=0.05)


def test_action_label_prefix(ds):
    """The FIRST train episodes in dataset order keep labels, nearest to the frame share."""
    loader = SequenceLoader(ds, cfg(batch_size=64, action_label_frac=0.3))
    frames = np.array([e.frames for e in loader.episodes])
    k = int(loader.labeled.sum())
    assert loader.labeled[:k].all() and not loader.labeled[k:].any()
    assert abs(frames[:k].sum() / frames.sum() - 0.3) <= frames.max() / frames.sum() / 2
    # Measured: items from labeled episodes ≈ their share of windows; masks follow the episode.
    windows = frames - 6 + 1
    p = windows[:k].sum() / windows.sum()
    hits, n = 0, 0
    for i in range(60):
        b = loader.batch(i)
        lab = torch.from_numpy(loader.labeled)[b["episode"]]
        assert torch.equal(b["action_mask"][:, 1:], lab[:, None].expand(-1, 5))
        assert (b["action"][~b["action_mask"]] == 0).all()
        hits, n = hits + int(lab.sum()), n + 64
    within(hits / n, p, n)


def test_action_label_fraction_extremes_and_holdout(ds):
    none = SequenceLoader(ds, cfg(action_label_frac=0.0))
    assert not none.labeled.any() and not none.batch(0)["action_mask"].any()
    assert SequenceLoader(ds, cfg(action_label_frac=1.0)).labeled.all()
    held = SequenceLoader(ds, cfg(action_label_frac=0.0), split="holdout")
    assert held.labeled.all(), "the holdout keeps labels for action-conditioned evaluation"


def test_action_label_domains(ds):
    loader = SequenceLoader(ds, cfg(action_label_domains=["overworld"]))
    for e, lab in zip(loader.episodes, loader.labeled):
        assert lab == (e.domain == "overworld")
    half = SequenceLoader(ds, cfg(action_label_domains=["overworld"], action_label_frac=0.5))
    over = [lab for e, lab in zip(half.episodes, half.labeled) if e.domain == "overworld"]
    assert over[0] and not over[-1] and not any(
        lab for e, lab in zip(half.episodes, half.labeled) if e.domain == "nether")


def test_labeled_prefix():
    assert labeled_prefix(np.array([10, 10, 10, 10]), 0.5) == 2
    assert labeled_prefix(np.array([10, 10, 10, 10]), 0.0) == 0
    assert labeled_prefix(np.array([10, 10, 10, 10]), 1.0) == 4
    assert labeled_prefix(np.array([100, 1, 1]), 0.3) == 0  # 0 frames is nearer to 30.6 than 100


def test_alternating_and_long_only_lengths(ds):
    alt = SequenceLoader(ds, cfg(long_every=4))
    lengths = [alt.batch(i)["image"].shape[1] for i in range(12)]
    assert lengths == [6, 6, 6, 12] * 3
    assert [SequenceLoader(ds, cfg()).batch(i)["image"].shape[1] for i in range(5)] == [6] * 5
    long = SequenceLoader(ds, cfg(length_schedule="long", long_every=4))
    assert {long.batch(i)["image"].shape[1] for i in range(6)} == {12}


# --------------------------------------------------------------------------- errors


def test_errors(ds):
    with pytest.raises(ConfigError, match="unknown events.*'nope'.*valid: collect_wood"):
        SequenceLoader(ds, cfg(tasks=["nope"]))
    with pytest.raises(DatasetError, match="no 'train' episode has T=500 frames"):
        SequenceLoader(ds, cfg(long_every=2, long_seq_len=500))
    with pytest.raises(DatasetError, match="no window of T=6 frames containing an event"):
        SequenceLoader(ds, cfg(relevant_frac=0.5, tasks=["collect_stone"]))
    with pytest.raises(ConfigError, match="long_seq_len=3 must be ≥ loader.seq_len=6"):
        SequenceLoader(ds, cfg(long_every=2, long_seq_len=3))
    with pytest.raises(ConfigError, match="split 'test'"):
        SequenceLoader(ds, cfg(), split="test")
    with pytest.raises(DatasetError, match="does not exist"):
        SequenceLoader(ds.root / "missing", cfg())


def test_config_fields_validate():
    with pytest.raises(ConfigError, match="loader.seq_len=0"):
        dataclasses.replace(LoaderConfig(), seq_len=0)


def test_default_tasks_are_the_agent_tasks(tmp_path):
    """With Crafter's event columns, task ids are indices into envs.tasks.AGENT_TASKS."""
    import crafter

    from dreamer4.envs.tasks import AGENT_TASKS

    names = tuple(crafter.constants.achievements)  # sorted: a different order than AGENT_TASKS
    ep = fake_episode(0, 30, "overworld")
    events = np.zeros((31, len(names)), bool)
    events[10, names.index("place_table")] = True
    ep = dataclasses.replace(ep, events=events, achievements=np.cumsum(events, 0).astype(np.int32),
                             event_names=names)
    ds = write_dataset(tmp_path / "ds", [ep], ["train"], identity={})
    loader = SequenceLoader(ds, cfg(relevant_frac=1.0))
    assert loader.tasks == AGENT_TASKS != names
    b = loader.batch(0)
    assert (b["task"] == AGENT_TASKS.index("place_table")).all() and (b["task_reward"].sum(1) == 1).all()


def test_health_change_from_the_recorded_health(tmp_path):
    """Δ health on entering frame t, from the episodes' `health` inventory column; 0 on the first row,
    and everywhere for episodes without one (the module fixture's)."""
    ep = fake_episode(0, 9, "overworld")
    health = np.array([9, 9, 7, 7, 7, 8, 8, 6, 0, 0], np.int32)
    ep = dataclasses.replace(ep, inventory=np.stack([np.arange(10), health], 1).astype(np.int32),
                             inventory_names=("wood", "health"))
    root = write_dataset(tmp_path / "ds", [ep], ["train"], identity={"synthetic": True})
    loader = SequenceLoader(root, cfg(batch_size=1, seq_len=10, long_seq_len=10))
    assert loader.health_change.tolist() == [0, 0, -2, 0, 0, 1, 0, -2, -6, 0]
    assert SequenceLoader(write_dataset(tmp_path / "ds0", [fake_episode(1, 9, "overworld")], ["train"],
                                        identity={"synthetic": True}), cfg()).health_change.tolist() == [0.0] * 10
