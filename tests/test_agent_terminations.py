"""Terminations as the continuation head and the calibration report see them: the loader's `terminal`
flag (death, not a time limit or a truncation), exact count intervals, holdout windows that keep every
death, and the predicted-vs-recorded comparison by hand."""

import numpy as np
import pytest
import torch

from dreamer4.config_load import load_config
from dreamer4.data.terminations import clopper_pearson, termination_stats


def _dataset(root, ends=("death", "limit", "truncated", "death"), T=12):
    """One episode per entry of `ends`: 'death' (done, discount 0), 'limit' (done, discount 1: the env's
    time limit), 'truncated' (no done: we stopped recording). The last episode is the holdout."""
    from dreamer4.data.episodes import Episode, write_dataset

    def episode(seed, end):
        done = np.zeros(T, bool)
        discount = np.ones(T, np.float32)
        if end != "truncated":
            done[-1] = True
        if end == "death":
            discount[-1] = 0.0
        events = np.zeros((T, 1), bool)
        events[3, 0] = True  # collect_wood at frame 3
        return Episode(image=np.full((T, 8, 8, 3), seed, np.uint8), action=np.zeros(T, np.int64),
                       reward=np.zeros(T, np.float32), done=done, discount=discount, events=events,
                       achievements=np.zeros((T, 1), np.int32), inventory=np.zeros((T, 0), np.int32),
                       event_names=("collect_wood",), inventory_names=(), domain="overworld", seed=seed)

    splits = ["train"] * (len(ends) - 1) + ["holdout"]
    return write_dataset(root, [episode(i, e) for i, e in enumerate(ends)], splits,
                         identity={"synthetic": True}).root


def test_loader_marks_deaths_only(tmp_path):
    from dreamer4.data.loader import SequenceLoader

    root = _dataset(tmp_path / "ds")
    cfg = load_config("smoke", overrides=["loader.seq_len=12", "loader.long_every=0", "loader.batch_size=6",
                                               "loader.tasks=[collect_wood]"]).loader
    loader = SequenceLoader(root, cfg, "train")
    ends = loader.ep_start[1:] - 1  # each episode's last frame
    assert loader.terminal[ends].tolist() == [True, False, False] and int(loader.terminal.sum()) == 1
    assert loader.done[ends].tolist() == [True, True, False]  # `done` also marks the time limit
    b = loader.batch(0)
    assert b["terminal"].dtype == torch.bool
    for i in range(b["terminal"].shape[0]):  # windows are whole episodes here: the flag sits at the end
        assert b["terminal"][i].tolist() == [False] * 11 + [int(b["episode"][i]) == 0]


def test_deaths_are_counted_with_exact_intervals(tmp_path):
    from scipy import stats as st

    stats = termination_stats(_dataset(tmp_path / "ds"))
    assert stats["train"]["episodes"] == 3 and stats["train"]["deaths"] == 1 and stats["holdout"]["deaths"] == 1
    assert stats["train"]["steps"] == 3 * 11 and stats["train"]["rate_per_step"] == pytest.approx(1 / 33)
    assert stats["all"]["deaths"] == 2 and stats["interval"] == "Clopper-Pearson"
    lo, hi = clopper_pearson(3, 33)  # the beta quantiles of the exact interval
    assert lo == pytest.approx(st.beta.ppf(0.025, 3, 31)) and hi == pytest.approx(st.beta.ppf(0.975, 4, 30))
    assert clopper_pearson(0, 10) == (0.0, pytest.approx(1 - 0.025 ** (1 / 10)))  # the closed form at k = 0
    assert clopper_pearson(10, 10)[1] == 1.0 and clopper_pearson(0, 0) == (0.0, 1.0)


def test_calibration_windows_keep_the_last_frame_of_every_episode(tmp_path):
    from dreamer4.agent.calibration import tiled_windows
    from dreamer4.data.loader import SequenceLoader

    root = _dataset(tmp_path / "ds", ends=("death", "truncated", "death", "limit"), T=11)
    cfg = load_config("smoke", overrides=["loader.seq_len=4", "loader.long_every=0", "loader.tasks=[collect_wood]"]).loader
    loader = SequenceLoader(root, cfg, "train")
    w = tiled_windows(loader, 4, seed=0)
    # 11 frames per episode, tiled backwards: starts 7, 3 (frames 0-2 left over) → 2 windows × 3 episodes
    assert w["z"].shape[:2] == (6, 4) and int(w["terminal"].sum()) == 2  # both train deaths are in
    assert w["terminal"][:, -1].sum() == 2 and not w["terminal"][:, :-1].any()
    assert w["task_reward"].sum() == 3  # collect_wood at frame 3: in the window of frames 3-6 of each episode
    few = tiled_windows(loader, 4, seed=0, limit=4)  # every episode's last window is kept first
    assert few["z"].shape[0] == 4 and int(few["terminal"].sum()) == 2


def test_calibration_compare_by_hand():
    from dreamer4.agent.calibration import compare

    c = compare(0.02, 10, 1000)  # recorded 1%, predicted 2%
    lo, hi = clopper_pearson(10, 1000)
    assert c["recorded"] == 0.01 and c["ratio"] == pytest.approx(2.0)
    assert c["ratio_ci"] == [pytest.approx(0.02 / hi), pytest.approx(0.02 / lo)]
    assert c["verdict"] == "inconclusive"  # [1.05, 3.7] straddles ×2
    assert compare(0.01, 1000, 100_000)["verdict"] == "within ×2"
    assert compare(0.4, 1000, 100_000)["verdict"] == "outside ×2"  # the ×40 of the first small run
    zero = compare(0.001, 0, 500)  # nothing recorded: the ratio is unbounded above
    assert zero["ratio"] is None and zero["ratio_ci"][1] is None and zero["ratio_ci"][0] > 0
