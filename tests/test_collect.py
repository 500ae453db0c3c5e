"""Collection: tiny end-to-end runs, the split scheme, resume after failures, identity checks."""

import json
import os
import shutil
from dataclasses import dataclass

import numpy as np
import pytest

from dreamer4.config_load import load_config
from dreamer4.data.collect import RandomPolicy, collect, identity, is_holdout, random_policy
from dreamer4.data.episodes import MANIFEST_NAME, Dataset, DatasetError, read_episode



def tiny(*more):
    return load_config("smoke", overrides=["collect.policy=random", "collect.episodes=3",
                                           "collect.length=40", "collect.workers=1", *more])


def stamps(root):
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (root / "episodes").glob("*.npz")}


class _Failing(RandomPolicy):
    def __init__(self, seed, at, kill):
        super().__init__(seed)
        self.at, self.kill, self.t = at, kill, 0

    def act(self, env):
        self.t += 1
        if self.t == self.at:
            if self.kill:
                os._exit(3)  # a worker dying mid-episode (OOM kill, segfault)
            raise RuntimeError("injected failure")
        return super().act(env)


@dataclass
class FailAt:
    """Policy factory (picklable for spawn) that fails episode `seed` at step `step`."""

    seed: int
    step: int
    kill: bool = False
    name = "random"  # same identity as the plain random policy, so the rerun resumes

    def __call__(self, cfg, seed):
        return _Failing(seed, self.step if seed == self.seed else -1, self.kill)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """One tiny collected dataset (3 episodes × ≤ 40 steps); tests work on copies."""
    root = tmp_path_factory.mktemp("collect") / "base"
    collect(tiny(), out=root, progress=False)
    return root


@pytest.fixture
def copy(base, tmp_path):
    shutil.copytree(base, tmp_path / "ds")
    return tmp_path / "ds"


def test_tiny_collect(base):
    cfg = tiny()
    ds = Dataset.open(base)
    assert [(e.index, e.seed, e.domain) for e in ds.episodes] == [(i, i, "overworld") for i in range(3)]
    assert [e.split for e in ds.episodes] == ["holdout", "train", "train"]
    m = json.loads((base / MANIFEST_NAME).read_text())
    assert m["counts"]["episodes"] == 3 and m["identity"] == identity(cfg, random_policy)
    assert m["runs"][0]["config_hash"] and m["runs"][0]["provenance"]["git_commit"] is not None
    ds.verify()
    for info in ds.episodes:
        ep = ds.read(info, extras=True)
        assert 1 <= ep.length <= 40 and info.length == ep.length
        assert ep.action[0] == 0 and ep.image.shape[1:] == (64, 64, 3)
        assert ep.extras["semantic"].shape[0] == len(ep)
        if ep.length < 40:  # died early: the episode ends there (one episode per world seed)
            assert ep.done[-1] and ep.discount[-1] == 0
        else:
            assert not ep.done.any()
        # Events are achievement increments, and reward +1 on a first unlock (Crafter).
        np.testing.assert_array_equal(ep.events[1:], np.diff(ep.achievements, axis=0) > 0)


def test_rerun_skips_and_extends(copy):
    root = copy
    before = stamps(root)
    collect(tiny(), out=root, progress=False)  # nothing to do
    assert stamps(root) == before
    assert len(json.loads((root / MANIFEST_NAME).read_text())["runs"]) == 1
    ds = collect(tiny("collect.episodes=5", "collect.workers=3"), out=root, progress=False)
    after = stamps(root)
    assert {k: after[k] for k in before} == before, "finished episodes were redone"
    assert len(after) == 5 and [e.split for e in ds.episodes] == ["holdout"] + ["train"] * 4
    assert len(ds.manifest["runs"]) == 2


def test_different_config_is_refused(copy):
    root = copy
    with pytest.raises(DatasetError, match=r"different config.*collect\.length: dataset has 40, this run has 30"):
        collect(tiny("collect.length=30"), out=root, progress=False)
    with pytest.raises(DatasetError, match=r"contractor\.noise"):
        collect(tiny("contractor.noise=0.5"), out=root, progress=False)
    collect(tiny("tokenizer.patch=8", "loader.seq_len=2"), out=root, progress=False)  # unrelated: fine


def test_foreign_folder_is_refused(tmp_path):
    (tmp_path / "ds" / "episodes").mkdir(parents=True)
    (tmp_path / "ds" / "episodes" / "x.npz").write_bytes(b"")
    with pytest.raises(DatasetError, match="episode files but no manifest.json"):
        collect(tiny(), out=tmp_path / "ds", progress=False)


@pytest.mark.parametrize("kill", [False, True], ids=["raise", "kill"])
def test_interrupted_collect_resumes(tmp_path, kill):
    """A worker fails mid-episode (exception, or the process dies). Nothing partial is visible,
    finished episodes stay listed, and the rerun records only what is missing."""
    root = tmp_path / "ds"
    cfg = tiny("collect.workers=2")
    match = "worker process died.*overworld episodes \\[.*1.*\\]" if kill else "episode overworld-1 \\(seed 1\\) failed"
    with pytest.raises(RuntimeError, match=match):
        collect(cfg, out=root, policy=FailAt(seed=1, step=20, kill=kill), progress=False)
    assert not (root / "episodes" / "overworld-000001.npz").exists()
    for path in (root / "episodes").glob("*.npz"):
        read_episode(path)  # every visible file is complete
    ds = Dataset.open(root, verify=True)
    assert "episodes/overworld-000001.npz" not in {e.file for e in ds.episodes}
    before = stamps(root)
    ds = collect(cfg, out=root, progress=False)
    assert len(ds) == 3
    after = stamps(root)
    assert {k: after[k] for k in before} == before, "finished episodes were redone"
    ds.verify()


def test_in_process_failure_keeps_finished(tmp_path):
    root = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="episode overworld-2 \\(seed 2\\) failed: RuntimeError: injected"):
        collect(tiny(), out=root, policy=FailAt(seed=2, step=5), progress=False)
    assert [e.index for e in Dataset.open(root).episodes] == [0, 1]


def test_finished_but_unlisted_episode_is_adopted(copy):
    """Killed between writing an episode and listing it: the rerun adopts the file."""
    root = copy
    m = json.loads((root / MANIFEST_NAME).read_text())
    m["episodes"] = m["episodes"][:1]
    (root / MANIFEST_NAME).write_text(json.dumps(m))
    before = stamps(root)
    with pytest.warns(UserWarning, match="not listed"):
        Dataset.open(root)
    ds = collect(tiny(), out=root, progress=False)
    assert len(ds) == 3 and stamps(root) == before


def test_holdout_scheme():
    for frac in (0.1, 0.25, 0.3, 1 / 3, 0.05):
        flags = [is_holdout(i, frac) for i in range(1000)]
        for n in (1, 6, 10, 64, 999):
            assert sum(flags[:n]) == int(np.ceil(round(n * frac, 9))), (frac, n)
    assert [i for i in range(30) if is_holdout(i, 0.1)] == [0, 10, 20]
    assert not any(is_holdout(i, 0.0) for i in range(100))


def test_contractor_collect(tmp_path):
    cfg = load_config("smoke", overrides=["collect.episodes=2", "collect.length=60", "collect.workers=1"])
    assert cfg.collect.policy == "contractor"
    ds = collect(cfg, out=tmp_path / "ds", progress=False)
    assert ds.identity["policy"] == "contractor"
    ep = ds.read(1)
    assert ep.events[:, ep.event_names.index("collect_wood")].any(), "the contractor gathers wood early"


def test_cli(tmp_path):
    from dreamer4.cli import main

    out = tmp_path / "cli"
    rc = main(["data", "collect", "--profile", "smoke", "--out", str(out), "collect.policy=random",
               "collect.episodes=2", "collect.length=8", "collect.workers=1"])
    assert rc == 0 and len(Dataset.open(out)) == 2


def test_collect_is_deterministic_and_holds_both_domains(base, tmp_path):
    """Same config → byte-identical episode files (a fresh process-free run vs the fixture's)."""
    a = collect(tiny("collect.episodes=2"), out=tmp_path / "a", progress=False)
    assert [e.sha256 for e in a.episodes] == [e.sha256 for e in Dataset.open(base).episodes[:2]]
    both = collect(tiny("collect.episodes=2"), out=tmp_path / "a", domain="nether", progress=False)
    assert [(e.index, e.domain) for e in both.episodes] == [
        (0, "overworld"), (0, "nether"), (1, "overworld"), (1, "nether")]
    assert both.manifest["counts"]["by_domain"]["nether"] == {"train": 1, "holdout": 1}
    assert not np.array_equal(both.read(0).image[0], both.read(1).image[0])
