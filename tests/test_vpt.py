"""VPT data path: action encoding and its inverse, frame layout, tasks, splits, and the importer on
tiny synthetic recordings (an OpenCV-written mp4 with a colour code per frame + a jsonl)."""

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from dreamer4.data import vpt
from dreamer4.data import vpt_frames as vf
from dreamer4.data import vpt_import as vi
from dreamer4.data.episodes import Dataset, DatasetError, read_episode, sha256_file
from dreamer4.data.vpt import (
    KEYS,
    MOUSE_CLASSES,
    NULL_MOUSE,
    RecordingError,
    VPTConfig,
    VPT_TASKS,
)
from dreamer4.data.vpt_frames import PAPER_LAYOUT

H, W = 36, 64  # tiny "native" recordings (16:9)


def colour(i: int) -> tuple[int, int, int]:
    """RGB code of frame i: flat frames survive mp4v within a few levels."""
    return (17 * i % 200 + 20, 240 - 13 * i % 200, 60 + 29 * i % 150)


def write_mp4(path: Path, frames: int, size=(H, W), fps=20) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (size[1], size[0]))
    assert writer.isOpened()
    for i in range(frames):
        frame = np.empty((*size, 3), np.uint8)
        frame[:] = colour(i)[::-1]  # OpenCV writes BGR
        writer.write(frame)
    writer.release()


def tick(keys=(), dx=0.0, dy=0.0, buttons=(), new_buttons=(), hotbar=0, gui=False, stats=None, **extra):
    t = {"mouse": {"dx": dx, "dy": dy, "buttons": list(buttons), "newButtons": list(new_buttons),
                   "x": 320.0, "y": 180.0},
         "keyboard": {"keys": list(keys)}, "isGuiOpen": gui, "hotbar": hotbar}
    if stats is not None:
        t["stats"] = stats
    t.update(extra)
    return t


def default_ticks(n: int, nether: bool = False) -> list[dict]:
    """Known keys, mouse moves and stats: a mine_log event at tick 4, craft_planks at tick 6."""
    base = {"minecraft.mine_block:minecraft.oak_log": 3, "minecraft.custom:minecraft.jump": 10}
    out = []
    for t in range(n):
        stats = dict(base)
        if t >= 4:
            stats["minecraft.mine_block:minecraft.oak_log"] = 4
        if t >= 6:
            stats["minecraft.craft_item:minecraft.oak_planks"] = 4
        if nether and t >= 3:
            stats["minecraft.pickup:minecraft.netherrack"] = 1
        keys = [["key.keyboard.w"], ["key.keyboard.space", "key.keyboard.left.shift"], [],
                ["key.keyboard.t"]][t % 4]
        out.append(tick(keys=keys, dx=[0, 10, -40, 200][t % 4], dy=[0, 3, 0, -80][t % 4],
                        buttons=[0] if t % 5 == 2 else [], stats=stats))
    return out


def write_recording(folder: Path, rid: str, ticks: list[dict], frames: int | None = None, **kw) -> None:
    write_mp4(folder / f"{rid}.mp4", len(ticks) + 1 if frames is None else frames, **kw)
    (folder / f"{rid}.jsonl").write_text("".join(json.dumps(t) + "\n" for t in ticks))


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    """A VPT-like download: good, nether, free-play (subset 6), and every kind of broken recording."""
    src = tmp_path_factory.mktemp("vpt") / "data"
    write_recording(src / "8.1", "alpha-1111-20220101-000000", default_ticks(10))  # 11 frames
    write_recording(src / "9.2", "bravo-2222-20220101-000500", default_ticks(10, nether=True), frames=10)
    write_recording(src / "6.13", "charlie-3333-20220101-001000", default_ticks(8))
    write_recording(src / "10.0", "delta-mismatch", default_ticks(10), frames=7)
    write_mp4(src / "10.0" / "echo-json.mp4", 9)
    (src / "10.0" / "echo-json.jsonl").write_text(json.dumps(tick()) + "\n" + '{"mouse": {"dx": 1, "dy"')
    (src / "10.0" / "foxtrot-video.mp4").write_bytes(b"not a video" * 50)
    (src / "10.0" / "foxtrot-video.jsonl").write_text(json.dumps(tick()) + "\n")
    write_mp4(src / "10.0" / "golf-orphan.mp4", 3)
    return src


@pytest.fixture(scope="module")
def imported(tree, tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    report = vi.import_vpt(tree, out, VPTConfig(height=H, width=W), progress=False)
    return report


# --------------------------------------------------------------------------- actions


def test_mu_law_camera_bins_reference_and_roundtrip():
    # Hand-computed reference of the foveated quantiser (μ = 10, maxval 10°, bin size 2).
    def ref(x):
        x = max(-10.0, min(10.0, x)) / 10
        y = math.copysign(math.log(1 + 10 * abs(x)) / math.log(11), x) * 10
        return round((y + 10) / 2)

    xs = np.array([-50, -10, -3.0, -0.6, -0.1, 0.0, 0.1, 0.3, 0.6, 1.5, 4.0, 9.9, 10, 400])
    bins = vpt.camera_to_bins(np.stack([xs, -xs], -1))
    assert bins[:, 0].tolist() == [ref(x) for x in xs]
    assert bins[:, 1].tolist() == [ref(-x) for x in xs]
    assert bins.min() == 0 and bins.max() == 10 and vpt.camera_to_bins(np.zeros(2)).tolist() == [5, 5]
    # foveated: near zero one bin is far narrower than at the edge
    centres = vpt.bins_to_camera(np.stack([np.arange(11)] * 2, -1))[:, 0]
    assert np.all(np.diff(centres) > 0) and np.diff(centres)[5] < np.diff(centres)[9] / 3
    # bins → continuous → bins and class → bins → class are identities over all 121 classes
    classes = np.arange(MOUSE_CLASSES)
    b = vpt.class_to_bins(classes)
    assert np.array_equal(vpt.camera_to_bins(vpt.bins_to_camera(b)), b)
    assert np.array_equal(vpt.bins_to_class(b), classes)
    assert vpt.camera_to_class(np.zeros(2)) == NULL_MOUSE == 60


def test_keys_vector_roundtrip():
    assert len(KEYS) == 23 and len(set(KEYS)) == 23
    rng = np.random.default_rng(0)
    for _ in range(50):
        names = tuple(k for k in KEYS if rng.random() < 0.3)
        vec = vpt.keys_to_vector(names)
        assert vec.dtype == bool and vpt.vector_to_keys(vec) == names
    with pytest.raises(ValueError, match="unknown key 'fly'"):
        vpt.keys_to_vector(["fly"])


def test_encode_ticks_keys_mouse_and_recorder_fixes():
    ticks = [
        tick(new_buttons=[0], buttons=[0], hotbar=2),  # attack held from the start: stuck
        tick(keys=["key.keyboard.w", "key.keyboard.f3"], buttons=[0], dx=10, dy=-5, hotbar=2),
        tick(buttons=[0, 1, 2], new_buttons=[0], hotbar=2),  # really pressed now
        tick(hotbar=5),  # scroll wheel: no key logged
        tick(keys=["key.keyboard.e"], dx=40, gui=True, hotbar=5),
        tick(hotbar=5),
    ]
    a = vpt.encode_ticks(ticks)
    pressed = [vpt.vector_to_keys(k) for k in a.keys]
    assert pressed == [(), ("forward",), ("attack", "use", "pickItem"), ("hotbar.6",), ("inventory",), ()]
    assert a.unmapped_keys == ("key.keyboard.f3",)
    # camera = (pitch, yaw) = (dy, dx) · 360/2400 degrees
    np.testing.assert_allclose(a.camera[1], [-0.75, 1.5])
    assert a.mouse[1] == vpt.camera_to_class(np.array([-0.75, 1.5]))
    assert a.null.tolist() == [True, False, False, False, False, True]
    # without the fix the stuck attack stays; a GUI-open tick of data version 6.9 doubles the counts
    assert vpt.encode_ticks(ticks, fix_stuck_attack=False).keys[0, KEYS.index("attack")]
    scaled = vpt.encode_ticks(ticks, version="6.9").camera[4]
    np.testing.assert_allclose(scaled, [0.0, 40 * 2 * vpt.CAMERA_SCALER], rtol=1e-6)


def test_decode_action_is_inverse_of_encoding():
    rng = np.random.default_rng(1)
    for _ in range(100):
        keys = rng.random(23) < 0.2
        mouse = int(rng.integers(MOUSE_CLASSES))
        ev = vpt.decode_action(keys, mouse)
        back = vpt.encode_ticks([ev])
        assert np.array_equal(back.keys[0], keys) and back.mouse[0] == mouse
        env = vpt.to_minerl(keys, mouse)
        assert set(env) == set(KEYS) | {"camera"} and env["forward"] == int(keys[0])
        assert vpt.camera_to_class(env["camera"]) == mouse


# --------------------------------------------------------------------------- frames


def test_paper_frame_layout_and_profile():
    from dreamer4.config_load import load_config

    lay = PAPER_LAYOUT
    assert lay.padded == (384, 640) and lay.grid == (24, 40) and lay.patch_tokens == 960
    assert (lay.spatial_tokens, lay.channels) == (256, 32) and lay.patch_dim == 768
    patches = vf.patchify(vf.pad_frames(np.zeros((1, 360, 640, 3), np.uint8), lay.pad), lay.patch)
    assert patches.shape == (1, 960, 768)
    assert vf.layout_of(load_config("paper")) == PAPER_LAYOUT
    with pytest.raises(ValueError, match="not divisible"):
        vf.FrameLayout(360, 640, (24, 0), 16, 512, 16, 300)


def test_patchify_matches_tokenizer():
    import torch

    from dreamer4.config import TokenizerConfig, TransformerConfig
    from dreamer4.tokenizer import Tokenizer

    small = TransformerConfig(width=16, depth=1, heads=2, kv_heads=2, context=2)
    cfg = TokenizerConfig(image_size=W, image_height=H, pad=(12, 0), patch=16, num_latents=4,
                          bottleneck_dim=2, encoder=small, decoder=small)
    frames = np.random.default_rng(0).integers(0, 256, (2, H, W, 3), dtype=np.uint8)
    ours = vf.patchify(vf.pad_frames(frames, (12, 0)), 16).astype(np.float32) / 255 * 2 - 1
    theirs = Tokenizer(cfg).patchify(torch.from_numpy(frames[None]).float() / 255)[0].numpy()
    np.testing.assert_allclose(ours, theirs, atol=1e-6)


def test_decode_frames_colour_code_and_cursor(tmp_path):
    write_mp4(tmp_path / "v.mp4", 12)
    info = vf.probe_video(tmp_path / "v.mp4")
    assert (info.frames, info.height, info.width, info.fps) == (12, H, W, 20.0)
    frames = list(vf.iter_frames(tmp_path / "v.mp4", 12, (H, W)))
    for i, f in enumerate(frames):
        assert np.abs(f.reshape(-1, 3).mean(0) - colour(i)).max() < 6, i  # RGB order, right frame
    cursors = [None] * 12
    cursors[3] = (100.0, 40.0)  # 720-high GUI space → (5, 2) at 36 px
    drawn = list(vf.iter_frames(tmp_path / "v.mp4", 12, (H, W), cursors))
    diff = np.abs(drawn[3].astype(int) - frames[3]).sum(-1) > 60
    ys, xs = np.nonzero(diff)
    assert diff.any() and ys.min() == 2 and xs.min() == 5
    assert all(np.array_equal(drawn[i], frames[i]) for i in range(12) if i != 3)
    small = list(vf.iter_frames(tmp_path / "v.mp4", 2, (H // 2, W // 2)))
    assert small[1].shape == (H // 2, W // 2, 3) and np.abs(small[1].mean((0, 1)) - colour(1)).max() < 6


def test_corrupt_files_name_the_file(tmp_path):
    bad = tmp_path / "x.mp4"
    bad.write_bytes(b"\x00" * 300)
    with pytest.raises(RecordingError, match="x.mp4.*cannot be opened"):
        vf.probe_video(bad)
    good = tmp_path / "y.mp4"
    write_mp4(good, 8)
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(RecordingError, match="cut.mp4"):
        vf.probe_video(cut)
    j = tmp_path / "y.jsonl"
    j.write_text(json.dumps(tick()) + "\n" + json.dumps({"mouse": {"dx": 1, "dy": 0, "buttons": []}}) + "\n")
    with pytest.raises(RecordingError, match=r"y.jsonl' line 2.*'mouse' and 'keyboard'") as e:
        vpt.read_ticks(j)
    assert e.value.reason == "corrupt_jsonl"
    j.write_text(json.dumps(tick()) + "\n" + '{"mouse": ')
    with pytest.raises(RecordingError, match=r"line 2 is not valid JSON \(the file ends mid-line"):
        vpt.read_ticks(j)


def test_fps_and_aspect_ratio_are_checked(tmp_path):
    cfg = VPTConfig(height=H, width=W)
    write_recording(tmp_path, "slow", default_ticks(4), fps=10)
    write_recording(tmp_path, "square", default_ticks(4), size=(32, 32))
    for rid, reason, text in (("slow", "fps", "runs at 10 FPS"), ("square", "resolution", "is 32×32")):
        rec = vpt.Recording(rid, tmp_path / f"{rid}.mp4", tmp_path / f"{rid}.jsonl")
        out = vi.import_recording(rec, 0, str(tmp_path / "ds"), cfg)
        assert out["status"] == "skipped" and out["reason"] == reason and text in out["message"], out


# --------------------------------------------------------------------------- events, domains, splits


STAT_FOR_TASK = {
    "mine_log": "mine_block:birch_log", "mine_cobblestone": "mine_block:stone",
    "mine_iron_ore": "mine_block:iron_ore", "mine_coal": "mine_block:coal_ore",
    "mine_diamond": "mine_block:diamond_ore", "craft_planks": "craft_item:spruce_planks",
    "craft_stick": "craft_item:stick", "craft_crafting_table": "craft_item:crafting_table",
    "craft_furnace": "craft_item:furnace", "craft_iron_ingot": "craft_item:iron_ingot",
    "craft_wooden_pickaxe": "craft_item:wooden_pickaxe", "craft_stone_pickaxe": "craft_item:stone_pickaxe",
    "craft_iron_pickaxe": "craft_item:iron_pickaxe",
    "open_crafting_table": "custom:interact_with_crafting_table",
    "open_furnace": "custom:interact_with_furnace", "place_crafting_table": "use_item:crafting_table",
    "place_furnace": "use_item:furnace", "use_wooden_pickaxe": "use_item:wooden_pickaxe",
    "use_stone_pickaxe": "use_item:stone_pickaxe", "use_iron_pickaxe": "use_item:iron_pickaxe",
}


def _stat(short: str) -> str:
    stat, item = short.split(":")
    return f"minecraft.{stat}:minecraft.{item}"


def test_each_task_fires_from_its_stat_and_baseline_is_not_an_event():
    from dreamer4.envs.tasks import PAPER_TASKS

    assert VPT_TASKS == PAPER_TASKS and set(STAT_FOR_TASK) == set(VPT_TASKS)
    for task, short in STAT_FOR_TASK.items():
        key = _stat(short)
        ticks = [tick(), tick(stats={key: 5}), tick(stats={key: 5}), tick(stats={key: 6}),
                 tick(stats={key: 6})]  # tick 0 has no stats: tick 1 is the baseline
        ev = vpt.tick_task_events(vpt.stat_increments(ticks))
        assert ev[:, VPT_TASKS.index(task)].tolist() == [False, False, False, True, False], task
        assert ev.sum() == 1, task
    # a counter appearing after the baseline is an event; decreases are not
    ticks = [tick(stats={"minecraft.custom:minecraft.jump": 1}),
             tick(stats={"minecraft.custom:minecraft.jump": 1, _stat("craft_item:stick"): 4}),
             tick(stats={"minecraft.custom:minecraft.jump": 0, _stat("craft_item:stick"): 4})]
    inc = vpt.stat_increments(ticks)
    assert inc == [{}, {("craft_item", "stick"): 4}, {}]
    assert vpt.parse_stat("minecraft.picked_up:minecraft.cobblestone") == ("pickup", "cobblestone")
    assert vpt.parse_stat("minecraft.custom:minecraft.jump") == ("custom", "jump")


def test_rows_align_actions_events_and_snapshots():
    ticks = default_ticks(10)
    for frames in (11, 10):
        rows = vpt.recording_rows(ticks, frames)
        acts = vpt.encode_ticks(ticks)
        assert rows.keys.shape == (frames, 23) and not rows.keys[0].any() and rows.mouse[0] == NULL_MOUSE
        assert np.array_equal(rows.keys[1:], acts.keys[:frames - 1])  # row r holds tick r-1's action
        assert np.array_equal(rows.mouse[1:], acts.mouse[:frames - 1])
        fired = {VPT_TASKS[k]: np.nonzero(rows.events[:, k])[0].tolist()
                 for k in range(20) if rows.events[:, k].any()}
        assert fired == {"mine_log": [4], "craft_planks": [6]}
        assert rows.domain == "overworld" and rows.unmapped_keys == ("key.keyboard.t",)


def test_nether_split_by_item_events():
    assert vpt.recording_rows(default_ticks(6, nether=True), 7).domain == "nether"
    end = [tick(stats={"x": 0}), tick(stats={"x": 0, _stat("mine_block:end_stone"): 1})]
    assert vpt.recording_domain(vpt.stat_increments(end)) == "nether"
    # Nether items in the session baseline only (earlier chunk), or non-item stats: overworld
    base = [tick(stats={_stat("mine_block:netherrack"): 9}), tick(stats={_stat("mine_block:netherrack"): 9})]
    assert vpt.recording_domain(vpt.stat_increments(base)) == "overworld"
    kill = [tick(stats={"x": 0}), tick(stats={"x": 0, _stat("custom:interact_with_blast_furnace"): 1})]
    assert vpt.recording_domain(vpt.stat_increments(kill)) == "overworld"
    for item in ("netherrack", "crimson_planks", "soul_sand", "nether_quartz_ore", "blaze_rod",
                 "purpur_block", "chorus_fruit", "shulker_shell", "blackstone", "ancient_debris"):
        inc = [{("pickup", item): 1}]
        assert vpt.nether_items(inc) == [item]
    for item in ("oak_log", "cobblestone", "obsidian", "ender_pearl", "stone", "iron_ore", "torch"):
        assert vpt.nether_items([{("mine_block", item): 1}]) == [], item


def test_split_by_chunk_hash_and_subsets():
    ids = [f"player{i}-abcdef{i:04d}-20220101-{i:06d}" for i in range(3000)]
    splits = [vpt.split_of(i, 0.1) for i in ids]
    assert splits == [vpt.split_of(i, 0.1) for i in ids]  # deterministic
    frac = splits.count("holdout") / len(ids)
    assert abs(frac - 0.1) < 4.5 * math.sqrt(0.09 / len(ids))
    # pieces of one 5-minute chunk share its split, whatever the chunk
    for rid in ids[:200]:
        assert {vpt.split_of(f"{rid}{s}", 0.1) for s in (".chunk_001", ".chunk_002", "_chunk3", "")} \
               == {vpt.split_of(rid, 0.1)}
    assert vpt.chunk_id("a-b.chunk_007") == "a-b" and vpt.recording_seed("a") == vpt.recording_seed("a")
    assert vpt.subset_of(("data", "6.13")) == (6, "6.13")
    assert vpt.subset_of(("all_10xx_Jun_29", "x")) == (10, None)
    assert vpt.subset_of(("downloads",)) == (None, None)


# --------------------------------------------------------------------------- import


def test_import_report_counts_every_recording(imported):
    c = imported.counts()
    assert c["found"] == 6 and c["imported"] == 3 and c["kept"] == 0
    assert c["skipped"] == {"unpaired": 1, "duplicate_id": 0, "excluded_subset": 0, "corrupt_jsonl": 1,
                            "corrupt_video": 1, "frame_tick_mismatch": 1, "fps": 0, "resolution": 0}
    assert c["last_tick_unfilmed"] == 1 and c["frames"] == 11 + 10 + 9
    msgs = {r: [s["message"] for s in v] for r, v in imported.skipped.items()}
    assert "delta-mismatch.mp4' decodes 7 frames but" in msgs["frame_tick_mismatch"][0]
    assert "echo-json.jsonl' line 2" in msgs["corrupt_jsonl"][0]
    assert "foxtrot-video.mp4" in msgs["corrupt_video"][0] and "golf-orphan.mp4" in msgs["unpaired"][0]
    saved = json.loads((imported.root / vi.REPORT_NAME).read_text())
    assert saved["counts"]["skipped"] == c["skipped"]


def test_imported_episodes_hold_frames_actions_events(imported, tree):
    ds = imported.dataset
    by_id = {m["id"]: f for f, m in ds.manifest["vpt"]["recordings"].items()}
    assert sorted(by_id) == ["alpha-1111-20220101-000000", "bravo-2222-20220101-000500",
                             "charlie-3333-20220101-001000"]
    infos = {i.file: i for i in ds.episodes}
    a = infos[by_id["alpha-1111-20220101-000000"]]
    b = infos[by_id["bravo-2222-20220101-000500"]]
    assert (a.domain, a.length, b.domain, b.length) == ("overworld", 10, "nether", 9)
    assert a.seed == vpt.recording_seed("alpha-1111-20220101-000000")
    assert a.split == vpt.split_of("alpha-1111-20220101-000000", 0.1)
    ep = ds.read(a)
    assert ep.image.shape == (11, H, W, 3) and ep.event_names == VPT_TASKS
    for i in range(11):
        assert np.abs(ep.image[i].reshape(-1, 3).mean(0) - colour(i)).max() < 6, i
    ticks = vpt.read_ticks(tree / "8.1" / "alpha-1111-20220101-000000.jsonl")
    acts = vpt.encode_ticks(ticks)
    with np.load(ds.root / a.file) as npz:
        assert np.array_equal(npz["action_keys"][1:], acts.keys)
        assert np.array_equal(npz["action_mouse"][1:], acts.mouse) and npz["action_mouse"][0] == NULL_MOUSE
        assert np.array_equal(npz["action"], npz["action_mouse"])
        assert npz["vpt_null"][0] and npz["vpt_camera"].dtype == np.float32
    assert np.nonzero(ep.events[:, VPT_TASKS.index("mine_log")])[0].tolist() == [4]
    assert ep.achievements[-1, VPT_TASKS.index("craft_planks")] == 1
    assert not ep.done.any() and (ep.reward == 0).all()
    # every listed file passes the dataset's checksums and the episode validator
    ds.verify()
    for info in ds.episodes:
        read_episode(ds.root / info.file)


def test_rerun_keeps_everything_and_identity_is_checked(imported, tree):
    sums = sorted(i.sha256 for i in imported.dataset.episodes)
    again = vi.import_vpt(tree, imported.root, VPTConfig(height=H, width=W), progress=False)
    assert again.imported == 0 and again.kept == 3
    assert sorted(i.sha256 for i in again.dataset.episodes) == sums
    with pytest.raises(DatasetError, match="vpt.height: dataset has 36, this run has 18"):
        vi.import_vpt(tree, imported.root, VPTConfig(height=18, width=32), progress=False)


def test_resume_after_interruption_equals_uninterrupted(tree, tmp_path, monkeypatch, imported):
    real = vi.import_recording
    calls = []

    def flaky(rec, *args):
        calls.append(rec.id)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(rec, *args)

    monkeypatch.setattr(vi, "import_recording", flaky)
    with pytest.raises(KeyboardInterrupt):
        vi.import_vpt(tree, tmp_path, VPTConfig(height=H, width=W), progress=False)
    assert len(Dataset.open(tmp_path).episodes) == 1
    monkeypatch.setattr(vi, "import_recording", real)
    resumed = vi.import_vpt(tree, tmp_path, VPTConfig(height=H, width=W), progress=False)
    assert resumed.kept == 1 and resumed.imported == 2
    key = lambda ds: sorted((i.file, i.sha256, i.split) for i in ds.episodes)  # noqa: E731
    assert key(resumed.dataset) == key(imported.dataset)


def test_on_error_stops_and_subsets_filter(tree, tmp_path):
    with pytest.raises(RecordingError, match="delta-mismatch.mp4' decodes 7 frames"):
        vi.import_vpt(tree, tmp_path / "strict", VPTConfig(height=H, width=W, on_error="error"),
                      progress=False)
    sub = vi.import_vpt(tree, tmp_path / "split", VPTConfig(height=H // 2, width=W // 2, subsets=[8, 9, 10]),
                        progress=False)
    assert sub.imported == 2 and sub.counts()["skipped"]["excluded_subset"] == 1
    assert "subset 6" in sub.skipped["excluded_subset"][0]["message"]
    ep = sub.dataset.read(0)
    assert ep.image.shape[1:] == (H // 2, W // 2, 3)


def test_parallel_import_matches_serial(tree, tmp_path, imported):
    par = vi.import_vpt(tree, tmp_path, VPTConfig(height=H, width=W, workers=2), progress=False)
    key = lambda ds: sorted((i.file, i.sha256) for i in ds.episodes)  # noqa: E731
    assert key(par.dataset) == key(imported.dataset)


def test_lost_file_is_reimported(imported, tree, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(imported.root, root)
    victim = root / imported.dataset.episodes[0].file
    digest = imported.dataset.episodes[0].sha256
    victim.unlink()
    with pytest.warns(UserWarning, match="listed but missing"):
        again = vi.import_vpt(tree, root, VPTConfig(height=H, width=W), progress=False)
    assert again.imported == 1 and again.kept == 2
    assert sha256_file(root / imported.dataset.episodes[0].file) == digest


# --------------------------------------------------------------------------- config, CLI, profiles


def test_config_section_and_validation():
    from dreamer4.config import Config, VPTConfig as SectionConfig
    from dreamer4.config_load import load_config
    from dreamer4.errors import ConfigError

    assert VPTConfig is SectionConfig and isinstance(Config().vpt, VPTConfig)
    cfg = load_config("smoke", overrides=["vpt.height=144", "vpt.width=256", "vpt.subsets=[8, 9, 10]"])
    assert (cfg.vpt.height, cfg.vpt.width, cfg.vpt.subsets) == (144, 256, [8, 9, 10])
    assert vi.vpt_config(cfg) is cfg.vpt
    for override, match in (("vpt.subsets=[5]", r"vpt\.subsets\[0\]: 5 is not one of 6"),
                            ("vpt.on_error=maybe", r"vpt\.on_error: 'maybe' is not one of"),
                            ("vpt.height=0", r"vpt\.height=0 must be ≥ 1"),
                            ("vpt.holdout_frac=1.5", r"vpt\.holdout_frac=1.5"),
                            ("vpt.hieght=3", r"vpt\.hieght.*did you mean 'height'")):
        with pytest.raises(ConfigError, match=match):
            load_config("smoke", overrides=[override])
    with pytest.raises(ConfigError, match="vpt.subsets=.*must be a subset"):
        VPTConfig(subsets=[11])  # built directly (import_vpt's Python API) it validates too
    # keyboard_mouse configs train on imported VPT frames: they must be the tokenizer's frames
    with pytest.raises(ConfigError, match="vpt.height=360 but the tokenizer's frame height is 64"):
        load_config("smoke", overrides=["dynamics.action_space=keyboard_mouse"])


def test_cli_import_vpt(tree, imported, tmp_path, monkeypatch, capsys):
    from dreamer4.cli import main, parse_args

    args = parse_args(["data", "import-vpt", "/v", "--out", "d", "vpt.height=144", "--profile", "gpu",
                       "--config", "f.yaml", "vpt.width=256"])
    assert (args.src, args.out, args.profile, args.config) == ("/v", "d", "gpu", ["f.yaml"])
    assert args.overrides == ["vpt.height=144", "vpt.width=256"]  # also after the options
    with pytest.raises(SystemExit):
        parse_args(["data", "import-vpt", "/v", "--outt", "d"])
    # runs: the default --out is data/vpt/<profile>, relative to the working folder
    monkeypatch.chdir(tmp_path)
    assert main(["data", "import-vpt", str(tree), f"vpt.height={H}", "--profile", "smoke", f"vpt.width={W}"]) == 0
    ds = Dataset.open(tmp_path / "data" / "vpt" / "smoke")
    key = lambda d: sorted((i.file, i.sha256) for i in d.episodes)  # noqa: E731
    assert key(ds) == key(imported.dataset)  # = import_vpt with VPTConfig(height=H, width=W)
    run = ds.manifest["runs"][0]
    assert run["config"]["profile"] == "smoke" and run["config"]["vpt"]["height"] == H
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:  # an error naming the path, without a traceback
        main(["data", "import-vpt", str(tmp_path / "nope"), "--profile", "smoke"])
    assert e.value.code == 1 and "nope' does not exist" in capsys.readouterr().err


@pytest.mark.parametrize("profile", ["gpu", "paper"])
def test_vpt_profile_overlays(profile):
    import torch

    from dreamer4.config import PROFILE_DIR
    from dreamer4.config_load import load_config
    from dreamer4.dynamics import DynamicsModel
    from dreamer4.tokenizer import Tokenizer

    cfg = load_config(profile, files=[PROFILE_DIR / f"vpt_{profile}.yaml"])
    assert cfg.dynamics.action_space == "keyboard_mouse" and cfg.loader.tasks is None
    assert str(cfg.path(cfg.data_dir)) == f"data/vpt/{profile}"  # = import-vpt's default --out
    lay = vf.layout_of(cfg)
    with torch.device("meta"):
        tok, dyn = Tokenizer(cfg.tokenizer), DynamicsModel.from_config(cfg)
    assert (tok.height, tok.width) == (cfg.vpt.height, cfg.vpt.width) == (lay.height, lay.width)
    assert tok.grid == lay.grid and tok.num_patches == lay.patch_tokens
    assert (dyn.spatial_tokens, dyn.channels) == (lay.spatial_tokens, lay.channels)
    assert [(c.name, c.size) for c in dyn.space.components] == [("keys", len(KEYS)), ("mouse", MOUSE_CLASSES)]
    if profile == "gpu":
        assert (cfg.vpt.height, cfg.vpt.width, tok.grid, tok.num_patches) == (144, 256, (9, 16), 144)
    else:
        assert lay == PAPER_LAYOUT and tok.num_patches == 960 and (tok.num_latents, tok.bottleneck_dim) == (512, 16)
        assert (dyn.spatial_tokens, dyn.channels, dyn.context) == (256, 32, 192)
        assert (cfg.loader.seq_len, cfg.loader.long_seq_len) == (64, 256)


# --------------------------------------------------------------------------- episodes and the loader


def test_imported_episodes_carry_the_action_arrays_as_extras(imported):
    from dreamer4.data.episodes import ACTION_EXTRAS

    ds = imported.dataset
    info = ds.episodes[0]
    ep = ds.read(info, extras=True)
    layout = {k: (v.dtype, v.shape) for k, v in ep.extras.items()}
    n = info.frames
    assert layout == {"action_keys": (np.dtype(bool), (n, 23)), "action_mouse": (np.dtype(np.int64), (n,)),
                      "vpt_camera": (np.dtype(np.float32), (n, 2)), "vpt_null": (np.dtype(bool), (n,)),
                      "vpt_gui": (np.dtype(bool), (n,))}
    assert np.array_equal(ep.extras["action_mouse"], ep.action)
    assert ds.read(info).extras == {} and set(ds.read(info, extras=ACTION_EXTRAS).extras) == set(ACTION_EXTRAS)
    # read back and written again through Episode (validated): the importer's exact arrays
    import io
    import zipfile

    from dreamer4.data.episodes import episode_bytes

    members = lambda f: {i.filename: zipfile.ZipFile(f).read(i) for i in zipfile.ZipFile(f).infolist()}  # noqa: E731
    assert members(io.BytesIO(episode_bytes(ep))) == members(ds.root / info.file)


LOADER_CFG = dict(batch_size=6, seq_len=4, long_seq_len=8, long_every=0, single_image_frac=0.0, seed=0)


def _vpt_model_config():
    from dreamer4.config_load import load_config

    # smoke-sized, reading the imported 36×64 frames (padded to 48×64 for 16-pixel patches)
    return load_config("smoke", overrides=["dynamics.action_space=keyboard_mouse", f"vpt.height={H}",
                                           f"vpt.width={W}", f"tokenizer.image_height={H}", "tokenizer.pad=[12, 0]"])


def test_loader_serves_keyboard_mouse_actions_to_the_dynamics_model(imported):
    import torch

    from dreamer4.config import LoaderConfig
    from dreamer4.data.loader import SequenceLoader
    from dreamer4.dynamics import DynamicsModel
    from dreamer4.tokenizer import Tokenizer

    ds = imported.dataset
    loader = SequenceLoader(ds, LoaderConfig(**LOADER_CFG, relevant_frac=0.5, action_label_frac=0.5))
    assert loader.action_space.name == "keyboard_mouse" and not loader.labeled.all()
    cfg = _vpt_model_config()
    torch.manual_seed(0)
    tok, model = Tokenizer(cfg.tokenizer).eval(), DynamicsModel.from_config(cfg).eval()
    for i in range(3):
        b = loader.batch(i)
        a, mask = b["action"], b["action_mask"]
        B, T = mask.shape
        assert set(a) == {"keys", "mouse"} and (a["keys"].shape, a["keys"].dtype) == ((B, T, 23), torch.bool)
        assert (a["mouse"].shape, a["mouse"].dtype) == ((B, T), torch.int64)
        for j in range(B):  # labels = the episode rows; zeros where masked
            info, s = loader.episodes[int(b["episode"][j])], int(b["start"][j])
            rows = ds.read(info, extras=True).extras
            m = mask[j].numpy()
            assert np.array_equal(a["keys"][j].numpy()[m], rows["action_keys"][s:s + T][m])
            assert np.array_equal(a["mouse"][j].numpy()[m], rows["action_mouse"][s:s + T][m])
            assert not a["keys"][j][~mask[j]].any() and not a["mouse"][j][~mask[j]].any()
        with torch.no_grad():
            z = tok.encode(b["image"])
            ones = torch.ones(B, T)
            out = model(z, ones, ones, a, mask, b["single_image"])
            tokens = model.action_encoder(a, mask, (B, T))
        assert out.pred.shape == z.shape == (B, T, cfg.tokenizer.num_latents, cfg.tokenizer.bottleneck_dim)
        unlabeled = model.action_encoder(None, None, (B, T))
        assert torch.equal(tokens[~mask], unlabeled[~mask]) and not torch.allclose(tokens[mask], unlabeled[mask])


def test_loader_tasks_are_the_vpt_tasks(imported, tmp_path):
    import dataclasses

    from dreamer4.config import LoaderConfig
    from dreamer4.data.episodes import write_dataset
    from dreamer4.data.loader import SequenceLoader

    loader = SequenceLoader(imported.dataset, LoaderConfig(**LOADER_CFG, relevant_frac=1.0))
    assert loader.tasks == VPT_TASKS == loader.event_names  # tasks=None: the dataset's 20 columns
    seen = set()
    for i in range(5):
        b = loader.batch(i)
        for j in range(len(b["task"])):
            k = int(b["task"][j])
            seen.add(VPT_TASKS[k])
            assert b["events"][j, 1:, k].any()  # the id indexes the event column that fired
            assert np.array_equal(b["task_reward"][j].numpy(), b["events"][j, :, k].numpy().astype(np.float32))
    assert seen == {"mine_log", "craft_planks"}  # the only events of the synthetic recordings
    sub = SequenceLoader(imported.dataset, LoaderConfig(**LOADER_CFG, relevant_frac=1.0, tasks=["craft_planks"]))
    assert sub.tasks == ("craft_planks",) and (sub.batch(0)["task"] == 0).all()
    on_device = SequenceLoader(imported.dataset, LoaderConfig(**LOADER_CFG), device="cpu").batch(0)["action"]
    assert {k: v.device.type for k, v in on_device.items()} == {"keys": "cpu", "mouse": "cpu"}
    # one dataset holds one action space
    ep = imported.dataset.read(0, extras=True)
    mixed = write_dataset(tmp_path / "mixed", [ep, dataclasses.replace(ep, extras={})], ["train", "train"],
                          identity={})
    with pytest.raises(DatasetError, match="lacks the action components"):
        SequenceLoader(mixed, LoaderConfig(**LOADER_CFG))
