"""Episode files and dataset folders: round trips, Recorder layout, every bad-input case."""

import io
import json
import zipfile

import numpy as np
import pytest

from dreamer4.data.episodes import (
    MANIFEST_NAME,
    Dataset,
    DatasetError,
    DatasetWarning,
    Episode,
    EpisodeError,
    episode_bytes,
    read_episode,
    write_dataset,
    write_episode,
)

NAMES = ("collect_wood", "place_table", "collect_stone")
INV = ("health", "wood")


def fake_episode(length=10, seed=0, domain="overworld", size=8, events_at=()):
    n = length + 1
    rng = np.random.default_rng(seed)
    events = np.zeros((n, len(NAMES)), bool)
    for t, name in events_at:
        events[t, NAMES.index(name)] = True
    return Episode(
        image=rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8),
        action=np.concatenate([[0], rng.integers(0, 17, length)]),
        reward=events.any(1).astype(np.float32),
        done=np.arange(n) == length,
        discount=np.where(np.arange(n) == length, 0.0, 1.0).astype(np.float32),
        events=events,
        achievements=np.cumsum(events, 0).astype(np.int32),
        inventory=rng.integers(0, 9, (n, len(INV))).astype(np.int32),
        event_names=NAMES,
        inventory_names=INV,
        domain=domain,
        seed=seed,
        extras={"semantic": rng.integers(0, 20, (n, 4, 4)).astype(np.uint8)},
    )


def assert_same(a: Episode, b: Episode):
    for f in ("image", "action", "reward", "done", "discount", "events", "achievements", "inventory"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert (a.event_names, a.inventory_names, a.domain, a.seed) == (b.event_names, b.inventory_names, b.domain, b.seed)


def test_round_trip(tmp_path):
    ep = fake_episode(12, seed=5, events_at=[(3, "collect_wood"), (7, "place_table")])
    digest = write_episode(tmp_path / "e.npz", ep)
    back = read_episode(tmp_path / "e.npz")
    assert_same(ep, back)
    np.testing.assert_array_equal(back.extras["semantic"], ep.extras["semantic"])
    assert back.length == 12 and len(back) == 13
    assert read_episode(tmp_path / "e.npz", extras=False).extras == {}
    # Fixed zip timestamps: equal episodes → equal bytes → equal checksums.
    assert episode_bytes(ep) == (tmp_path / "e.npz").read_bytes()
    import hashlib
    assert digest == hashlib.sha256((tmp_path / "e.npz").read_bytes()).hexdigest()


def test_layout_is_a_superset_of_crafter_recorder(tmp_path):
    """Keys, row counts and row-0 convention match what crafter.Recorder writes."""
    import crafter

    from dreamer4.data.collect import RandomPolicy, record_episode
    from dreamer4.envs.crafter import CrafterEnv

    env = crafter.Recorder(crafter.Env(length=6, seed=0), tmp_path / "rec", save_stats=False,
                           save_video=False, save_episode=True)
    env.reset()
    done = False
    while not done:
        _, _, done, _ = env.step(1)
    (rec_file,) = (tmp_path / "rec").glob("*.npz")
    rec = dict(np.load(rec_file))
    ours = record_episode(CrafterEnv(0, length=6), RandomPolicy(0), 6)
    write_episode(tmp_path / "ours.npz", ours)
    mine = dict(np.load(tmp_path / "ours.npz"))
    missing = set(rec) - set(mine)
    assert not missing, f"keys of crafter.Recorder missing from our layout: {missing}"
    for key in rec:
        assert mine[key].shape == rec[key].shape, key
    assert mine["action"][0] == 0 and not mine["done"][:-1].any() and mine["done"][-1]


# --------------------------------------------------------------------------- bad files


def _write(tmp_path, data: bytes, name="bad.npz"):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def test_truncated_file(tmp_path):
    data = episode_bytes(fake_episode())
    for cut in (10, len(data) // 2, len(data) - 5):
        path = _write(tmp_path, data[:cut])
        with pytest.raises(EpisodeError, match="bad.npz.*corrupt or truncated"):
            read_episode(path)


def test_corrupt_file(tmp_path):
    data = bytearray(episode_bytes(fake_episode(40)))
    # Flip bytes inside the first member's deflate stream (the image): a bad CRC or zlib error.
    start = data.index(b"image.npy") + 200
    data[start:start + 64] = bytes(255 - b for b in data[start:start + 64])
    with pytest.raises(EpisodeError, match="bad.npz.*corrupt or truncated"):
        read_episode(_write(tmp_path, bytes(data)))


def test_not_an_npz(tmp_path):
    with pytest.raises(EpisodeError, match="corrupt or truncated"):
        read_episode(_write(tmp_path, b"hello world, not a zip"))
    buf = io.BytesIO()
    np.save(buf, np.zeros(3))
    with pytest.raises(EpisodeError, match="not an .npz"):
        read_episode(_write(tmp_path, buf.getvalue()))
    with pytest.raises(EpisodeError, match="does not exist"):
        read_episode(tmp_path / "nope.npz")


def _rewrite(tmp_path, mutate):
    arrays = fake_episode().to_arrays()
    mutate(arrays)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return _write(tmp_path, buf.getvalue())


def test_pickled_arrays_are_refused(tmp_path):
    path = _rewrite(tmp_path, lambda a: a.update(domain=np.array({"evil": 1}, dtype=object)))
    with pytest.raises(EpisodeError, match="corrupt or truncated"):
        read_episode(path)


def test_missing_keys(tmp_path):
    path = _rewrite(tmp_path, lambda a: a.pop("action"))
    with pytest.raises(EpisodeError, match=r"bad.npz.*missing keys \['action'\]"):
        read_episode(path)
    path = _rewrite(tmp_path, lambda a: a.pop("achievement_place_table"))
    with pytest.raises(EpisodeError, match="achievement_place_table"):
        read_episode(path)


def test_inconsistent_lengths(tmp_path):
    path = _rewrite(tmp_path, lambda a: a.update(reward=a["reward"][:-1]))
    with pytest.raises(EpisodeError, match="inconsistent lengths.*reward"):
        read_episode(path)
    path = _rewrite(tmp_path, lambda a: a.update(events=a["events"][:-2]))
    with pytest.raises(EpisodeError, match="'events' has shape"):
        read_episode(path)


def test_bad_dtypes_and_values(tmp_path):
    path = _rewrite(tmp_path, lambda a: a.update(image=a["image"].astype(np.float32)))
    with pytest.raises(EpisodeError, match="'image' must be uint8"):
        read_episode(path)
    path = _rewrite(tmp_path, lambda a: a.update(domain=np.array("end")))
    with pytest.raises(EpisodeError, match="'domain' must be one of"):
        read_episode(path)
    path = _rewrite(tmp_path, lambda a: a.update(done=np.ones_like(a["done"])))
    with pytest.raises(EpisodeError, match="'done' is set before the last row"):
        read_episode(path)


def test_writer_validates_and_leaves_nothing(tmp_path):
    ep = fake_episode()
    ep.reward = ep.reward[:-1]
    with pytest.raises(EpisodeError, match="inconsistent lengths"):
        write_episode(tmp_path / "e.npz", ep)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- dataset folders


def make_ds(root, n=4, **kw):
    eps = [fake_episode(8 + i, seed=i, **kw) for i in range(n)]
    return write_dataset(root, eps, ["holdout"] + ["train"] * (n - 1), identity={"test": 1})


def test_dataset_open_and_read(tmp_path):
    ds = make_ds(tmp_path / "ds")
    assert len(ds) == 4 and [e.length for e in ds.episodes] == [8, 9, 10, 11]
    assert [e.split for e in ds.select("train")] == ["train"] * 3
    assert ds.manifest["counts"] == {"episodes": 4, "steps": 38, "train": 3, "holdout": 1,
                                     "by_domain": {"overworld": {"train": 3, "holdout": 1}}}
    assert_same(ds.read(2), fake_episode(10, seed=2))
    ds.verify()


def test_dataset_order_interleaves_domains(tmp_path):
    eps = [fake_episode(5, seed=s, domain=d) for d in ("nether", "overworld") for s in range(2)]
    ds = write_dataset(tmp_path / "ds", eps, ["train"] * 4, identity={})
    assert [(e.index, e.domain) for e in ds.episodes] == [
        (0, "overworld"), (0, "nether"), (1, "overworld"), (1, "nether")]
    assert [e.domain for e in ds.select(domains=["nether"])] == ["nether", "nether"]


def test_missing_folder_and_manifest(tmp_path):
    with pytest.raises(DatasetError, match="nope.*does not exist"):
        Dataset.open(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="empty.*has no manifest.json"):
        Dataset.open(tmp_path / "empty")
    ds = make_ds(tmp_path / "ds")
    (ds.root / MANIFEST_NAME).write_text("{ not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        Dataset.open(ds.root)


def test_manifest_version_and_entries(tmp_path):
    ds = make_ds(tmp_path / "ds")
    m = json.loads((ds.root / MANIFEST_NAME).read_text())
    (ds.root / MANIFEST_NAME).write_text(json.dumps({**m, "version": 99}))
    with pytest.raises(DatasetError, match="manifest version 99"):
        Dataset.open(ds.root)
    bad = {**m, "episodes": [{**m["episodes"][0], "split": "test"}]}
    (ds.root / MANIFEST_NAME).write_text(json.dumps(bad))
    with pytest.raises(DatasetError, match="split 'test'"):
        Dataset.open(ds.root)


def test_manifest_lists_missing_file(tmp_path):
    ds = make_ds(tmp_path / "ds")
    (ds.root / ds.episodes[1].file).unlink()
    with pytest.raises(DatasetError, match=f"lists '{ds.episodes[1].file}'.*does not exist"):
        Dataset.open(ds.root)


def test_truncated_file_caught_at_open(tmp_path):
    ds = make_ds(tmp_path / "ds")
    path = ds.root / ds.episodes[2].file
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(EpisodeError, match=f"{path.name}.*has 100 bytes, the manifest expects"):
        Dataset.open(ds.root)


def test_checksum_mismatch_lazy_and_eager(tmp_path):
    ds = make_ds(tmp_path / "ds")
    path = ds.root / ds.episodes[3].file
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped bit pattern, same size: only the checksum can tell
    path.write_bytes(bytes(data))
    ds = Dataset.open(ds.root)  # cheap open: no hashing, passes
    ds.read(0)  # other episodes are fine
    with pytest.raises(EpisodeError, match=f"{path.name}.*fails its checksum"):
        ds.read(3)
    with pytest.raises(EpisodeError, match=f"{path.name}.*fails its checksum"):
        Dataset.open(ds.root, verify=True)


def test_length_mismatch(tmp_path):
    ds = make_ds(tmp_path / "ds")
    m = json.loads((ds.root / MANIFEST_NAME).read_text())
    m["episodes"][1]["length"] += 3
    (ds.root / MANIFEST_NAME).write_text(json.dumps(m))
    ds = Dataset.open(ds.root)
    with pytest.raises(EpisodeError, match="holds length=9.*manifest expects length=12"):
        ds.read(1)


def test_unlisted_files_warn_and_tmp_files_are_ignored(tmp_path):
    ds = make_ds(tmp_path / "ds")
    write_episode(ds.root / "episodes" / "overworld-000099.npz", fake_episode())
    (ds.root / "episodes" / ".overworld-000100.npz.abc.tmp").write_bytes(b"half")
    with pytest.warns(DatasetWarning, match="1 episode file.*overworld-000099.npz"):
        ds2 = Dataset.open(ds.root)
    assert len(ds2) == 4


def test_duplicate_entries(tmp_path):
    ds = make_ds(tmp_path / "ds")
    m = json.loads((ds.root / MANIFEST_NAME).read_text())
    m["episodes"].append(m["episodes"][0])
    (ds.root / MANIFEST_NAME).write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="listed twice"):
        Dataset.open(ds.root)


def test_recorder_zip_members_are_npy(tmp_path):
    """Our files are plain .npz archives: numpy can open them without our reader."""
    write_episode(tmp_path / "e.npz", fake_episode())
    with zipfile.ZipFile(tmp_path / "e.npz") as zf:
        assert all(n.endswith(".npy") for n in zf.namelist())
    with np.load(tmp_path / "e.npz", allow_pickle=False) as npz:
        assert npz["image"].dtype == np.uint8


def test_vpt_action_extras_are_validated_and_read_by_name(tmp_path):
    """VPT's per-row arrays are optional extras with a fixed dtype and shape (docs/vpt.md)."""
    ep = fake_episode()  # the length `_rewrite` uses
    n = len(ep)
    rng = np.random.default_rng(0)
    vpt = {"action_keys": rng.random((n, 23)) < 0.3, "action_mouse": rng.integers(0, 121, n),
           "vpt_camera": rng.normal(size=(n, 2)).astype(np.float32), "vpt_null": np.zeros(n, bool),
           "vpt_gui": np.ones(n, bool)}
    ep.extras.update(vpt)
    write_episode(tmp_path / "e.npz", ep)
    back = read_episode(tmp_path / "e.npz")
    assert list(back.extras) == ["semantic", *vpt]
    for k, v in vpt.items():
        np.testing.assert_array_equal(back.extras[k], v, err_msg=k)
    assert set(read_episode(tmp_path / "e.npz", extras=["action_keys", "action_mouse"]).extras) == {
        "action_keys", "action_mouse"}
    with pytest.raises(ValueError, match="unknown episode extras \\['nope'\\]"):
        read_episode(tmp_path / "e.npz", extras=["nope"])
    for key, bad, match in (("action_keys", vpt["action_keys"].astype(np.float32), "'action_keys' must be bool"),
                            ("vpt_camera", np.zeros((n, 3), np.float32), r"'vpt_camera' must be float32 \(N, 2\)"),
                            ("action_mouse", vpt["action_mouse"][:-1], "inconsistent lengths")):
        path = _rewrite(tmp_path, lambda a: a.update({**vpt, key: bad}))
        with pytest.raises(EpisodeError, match=match):
            read_episode(path)
    half = fake_episode()
    half.extras["action_keys"] = vpt["action_keys"]
    with pytest.raises(ValueError, match="without \\['action_mouse'\\]: action components are stored together"):
        write_episode(tmp_path / "h.npz", half)
