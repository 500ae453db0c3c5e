"""Import a VPT contractor download into the suite's episode format (`dreamer4 data import-vpt`).

`import_vpt(src, out, cfg)` finds every `<id>.mp4` + `<id>.jsonl` pair under `src`, turns each
recording into one episode file (`dreamer4.data.vpt` does the reading and encoding) and lists it in
`out/manifest.json`, the same dataset folder `dreamer4.data.episodes.Dataset` opens for Crafter data.
Paper appendix A "Minecraft VPT"; docs/vpt.md.

Episode file = the common layout (docs/data.md) with VPT's content, plus per-row arrays that
`read_episode` tolerates and ignores until `Episode` learns them (see `ACTION_ARRAYS`):

    image         (N, H, W, 3) uint8   vpt.height × vpt.width (360×640 native)
    action        (N,) int64           the mouse class (same as action_mouse); row 0: NULL_MOUSE
    action_keys   (N, 23) bool         the `keys` component of the `keyboard_mouse` space
    action_mouse  (N,) int64           the `mouse` component (121 classes)
    vpt_camera    (N, 2) float32       camera degrees (pitch, yaw) before quantisation
    vpt_null      (N,) bool            null action (VPT drops these for behaviour cloning)
    vpt_gui       (N,) bool            a GUI (inventory, crafting table, ...) is open at frame r
    events / achievement_<task>        the 20 tasks of tab:mc_tasks (event_names = VPT_TASKS)
    ainventory_<item>                  the 12 milestone items of tab:mc_items from the jsonl inventory
    reward 0, discount 1, done False   (recordings are cut from longer sessions: never terminal)
    domain, seed                       'overworld' | 'nether'; seed = recording_seed(recording id)

Choices:
- **Frame-accurate, streamed.** Each video is decoded twice: once to count frames exactly (container
  counts are estimates), once to write them straight into the `.npz` (never the whole recording in
  RAM: a native 5-minute chunk is 4 GB of pixels).
- **Nothing silently dropped.** Recordings that cannot be imported (no pair, excluded subset,
  corrupt jsonl or video, frame/tick disagreement, wrong FPS or aspect ratio) are listed by reason in the report
  (`out/vpt_import.json` and the manifest's `vpt.skipped`); `vpt.on_error=error` stops at the first.
  Imported recordings whose video has no frame after the last tick are counted
  (`last_tick_unfilmed`): that tick's action has no observed effect and is not in the episode.
- **Stable numbering, resumable.** Recordings are processed in id order; the manifest's `vpt.plan`
  fixes each one's episode index the first time it is seen, so an interrupted-and-resumed import
  writes the same files as an uninterrupted one. Files and manifest are written atomically; a rerun
  keeps listed files and redoes the rest (a file written but not yet listed is simply rewritten).
- **Identity.** Everything that changes the pixels, actions or splits (`vpt.{height, width,
  holdout_frac, subsets, draw_cursor, fix_stuck_attack}`, the key/camera/task tables, format
  versions) is hashed into the manifest; a rerun with a different identity fails naming the keys.
  `max_recordings`, `workers` and `on_error` are free, so a dataset can be grown.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
import zipfile
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from dreamer4.data.episodes import (
    EPISODE_DIR,
    EPISODE_VERSION,
    MANIFEST_NAME,
    Dataset,
    DatasetError,
    Episode,
    EpisodeInfo,
    episode_file,
    identity_hash,
    load_manifest,
    make_manifest,
    sha256_file,
    write_manifest,
)
from dreamer4.data.vpt import (
    CAMERA_BINS,
    CAMERA_BINSIZE,
    CAMERA_MAXVAL,
    CAMERA_MU,
    CAMERA_SCALER,
    FPS,
    KEYS,
    MILESTONE_ITEMS,
    NATIVE_HEIGHT,
    NATIVE_WIDTH,
    VPT_TASKS,
    Recording,
    RecordingError,
    VPTConfig,
    check_alignment,
    find_recordings,
    read_ticks,
    recording_rows,
    split_of,
)
from dreamer4.data.vpt_frames import iter_frames, probe_video
from dreamer4.io import atomic_write, atomic_write_json

IMPORT_VERSION = 1
REPORT_NAME = "vpt_import.json"
MANIFEST_EVERY_S = 5.0
FPS_TOLERANCE = 0.5
# Per-row arrays beyond the common layout (proposed for `episodes._EXTRA_KEYS`).
ACTION_ARRAYS = ("action_keys", "action_mouse", "vpt_camera", "vpt_null", "vpt_gui")
SKIP_REASONS = ("unpaired", "duplicate_id", "excluded_subset", "corrupt_jsonl", "corrupt_video",
                "frame_tick_mismatch", "fps", "resolution")
DATA_ERRORS = SKIP_REASONS[3:]  # what vpt.on_error applies to


# --------------------------------------------------------------------------- report


@dataclass
class ImportReport:
    root: Path
    found: int = 0  # recordings (pairs) found under src, duplicates excluded
    selected: int = 0  # eligible and within max_recordings
    imported: int = 0  # written by this run
    kept: int = 0  # already in the dataset from an earlier run
    frames: int = 0  # frames written by this run
    last_tick_unfilmed: int = 0  # imported by this run with frames = ticks
    skipped: dict[str, list[dict]] = field(default_factory=lambda: {r: [] for r in SKIP_REASONS})
    dataset: Dataset | None = None

    def skip(self, reason: str, rid: str, message: str) -> None:
        self.skipped[reason].append({"id": rid, "message": message})

    def counts(self) -> dict[str, Any]:
        return {"found": self.found, "selected": self.selected, "imported": self.imported,
                "kept": self.kept, "frames": self.frames, "hours": round(self.frames / FPS / 3600, 4),
                "last_tick_unfilmed": self.last_tick_unfilmed,
                "skipped": {r: len(v) for r, v in self.skipped.items()}}

    def to_json(self) -> dict:
        return {"counts": self.counts(), "skipped": {r: v for r, v in self.skipped.items() if v}}

    def summary(self) -> str:
        c = self.counts()
        skipped = ", ".join(f"{n} {r}" for r, n in c["skipped"].items() if n) or "none"
        return (f"VPT import into {str(self.root)!r}: {c['found']} recordings found, {c['selected']} "
                f"selected; imported {c['imported']} now ({c['frames']} frames, {c['hours']:.2f} h), "
                f"{c['kept']} kept from earlier runs; skipped: {skipped}; "
                f"{c['last_tick_unfilmed']} with the last tick unfilmed")


# --------------------------------------------------------------------------- one recording


def episode_arrays(rec: Recording, rows, n: int) -> dict[str, np.ndarray]:
    """The episode's arrays except `image` (validated by `Episode.to_arrays` on a placeholder image)."""
    zeros = np.zeros(n, np.float32)
    ep = Episode(
        image=np.zeros((n, 1, 1, 3), np.uint8), action=rows.mouse, reward=zeros,
        done=np.zeros(n, bool), discount=np.ones(n, np.float32), events=rows.events,
        achievements=np.cumsum(rows.events, 0).astype(np.int32), inventory=rows.inventory,
        event_names=VPT_TASKS, inventory_names=tuple(MILESTONE_ITEMS), domain=rows.domain, seed=rec.seed)
    arrays = ep.to_arrays()
    del arrays["image"]
    arrays.update(action_keys=rows.keys, action_mouse=rows.mouse, vpt_camera=rows.camera,
                  vpt_null=rows.null, vpt_gui=rows.gui)
    return arrays


def _zip_info(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))  # fixed: equal bytes
    info.compress_type = zipfile.ZIP_DEFLATED
    return info


def write_streamed_episode(path: Path, arrays: dict[str, np.ndarray], shape: tuple[int, ...],
                           frames: Iterable[np.ndarray]) -> str:
    """Atomically write an episode `.npz` whose `image` (shape `shape`) is streamed from `frames`
    (the layout of `episodes.write_episode`, fixed zip timestamps included). Returns its sha256."""

    def write(f):
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            with zf.open(_zip_info("image"), "w", force_zip64=True) as g:
                np.lib.format.write_array_header_1_0(
                    g, {"descr": np.lib.format.dtype_to_descr(np.dtype(np.uint8)),
                        "fortran_order": False, "shape": tuple(shape)})
                count = 0
                for frame in frames:
                    assert frame.shape == tuple(shape[1:]) and frame.dtype == np.uint8, (
                        f"frame {count}: {frame.shape} {frame.dtype}, expected {shape[1:]} uint8")
                    g.write(np.ascontiguousarray(frame).data)
                    count += 1
                if count != shape[0]:
                    raise RecordingError(f"{str(path)!r}: got {count} frames, expected {shape[0]}")
            for key, value in arrays.items():
                with zf.open(_zip_info(key), "w", force_zip64=True) as g:
                    np.lib.format.write_array(g, np.asarray(value), allow_pickle=False)

    atomic_write(path, write)
    return sha256_file(path)


def import_recording(rec: Recording, index: int, root: str, cfg: VPTConfig) -> dict:
    """Import one recording as episode `index` (worker). Returns {'status': 'ok', 'entry', 'meta'} or
    {'status': 'skipped', 'reason', 'message'}; only bugs raise."""
    try:
        ticks = read_ticks(rec.actions)
        video = probe_video(rec.video)
        if abs(video.fps - FPS) > FPS_TOLERANCE:
            raise RecordingError(f"video {str(rec.video)!r} runs at {video.fps:g} FPS; VPT "
                                 f"recordings are {FPS} FPS", "fps")
        if abs(video.width * cfg.height - video.height * cfg.width) > 0.01 * video.height * cfg.width:
            raise RecordingError(f"video {str(rec.video)!r} is {video.width}×{video.height}, not the "
                                 f"aspect ratio of vpt.width×height = {cfg.width}×{cfg.height} "
                                 f"(VPT recordings are {NATIVE_WIDTH}×{NATIVE_HEIGHT})", "resolution")
        try:
            alignment = check_alignment(rec, video.frames, len(ticks))
        except RecordingError as e:
            if video.declared > video.frames:
                raise type(e)(f"{e}; the container declares {video.declared} frames (truncated "
                              f"or corrupt video?)", e.reason) from None
            raise
        n = video.frames
        rows = recording_rows(ticks, n, version=rec.version, fix_stuck_attack=cfg.fix_stuck_attack,
                              draw_cursor=cfg.draw_cursor)
        arrays = episode_arrays(rec, rows, n)
        rel = episode_file(rows.domain, index)
        frames = iter_frames(rec.video, n, (cfg.height, cfg.width), rows.cursor)
        digest = write_streamed_episode(Path(root) / rel, arrays, (n, cfg.height, cfg.width, 3), frames)
    except RecordingError as e:
        return {"status": "skipped", "id": rec.id, "reason": e.reason, "message": str(e)}
    entry = EpisodeInfo(file=rel, index=index, seed=rec.seed, domain=rows.domain, length=n - 1,
                        split=split_of(rec.id, cfg.holdout_frac), sha256=digest,
                        bytes=(Path(root) / rel).stat().st_size)
    meta = {"id": rec.id, "chunk": rec.chunk, "subset": rec.subset, "version": rec.version,
            "video": str(rec.video), "ticks": len(ticks), "frames": n, "alignment": alignment,
            "source_size": [video.height, video.width], "nether_items": rows.nether_items[:10],
            "null_frac": round(float(rows.null[1:].mean()) if n > 1 else 0.0, 4),
            "gui_frac": round(float(rows.gui.mean()), 4), "unmapped_keys": list(rows.unmapped_keys)}
    return {"status": "ok", "entry": entry.to_json(), "meta": meta}


# --------------------------------------------------------------------------- dataset


def vpt_config(cfg: Any) -> VPTConfig:
    """A `VPTConfig`, or the `vpt` section of a resolved `Config`."""
    if isinstance(cfg, VPTConfig):
        return cfg
    section = getattr(cfg, "vpt", None)
    if isinstance(section, VPTConfig):
        return section
    if dataclasses.is_dataclass(section):  # a copy of the dataclass living in dreamer4.config
        return VPTConfig(**dataclasses.asdict(section))
    raise TypeError(f"import_vpt needs a Config with a `vpt` section or a VPTConfig, got {type(cfg).__name__}")


def identity(cfg: VPTConfig) -> dict:
    """Everything that determines the imported data (not max_recordings / workers / on_error)."""
    keys = ("height", "width", "holdout_frac", "subsets", "draw_cursor", "fix_stuck_attack")
    return {
        "source": "vpt",
        "importer_version": IMPORT_VERSION,
        "episode_version": EPISODE_VERSION,
        "vpt": {k: getattr(cfg, k) for k in keys},
        "action_space": "keyboard_mouse",
        "keys": list(KEYS),
        "camera": {"scaler": CAMERA_SCALER, "maxval": CAMERA_MAXVAL, "binsize": CAMERA_BINSIZE,
                   "mu": CAMERA_MU, "bins": CAMERA_BINS},
        "event_names": list(VPT_TASKS),
        "inventory_names": list(MILESTONE_ITEMS),
    }


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _diff(a.get(k), b.get(k), f"{prefix}.{k}".lstrip("."))]
    return [] if a == b else [f"{prefix}: dataset has {a!r}, this run has {b!r}"]


def _run_record(cfg: Any, vcfg: VPTConfig, src: Path) -> dict:
    from dreamer4.config import Config
    from dreamer4.records import provenance, run_record

    if isinstance(cfg, Config):
        return run_record(cfg, command="data import-vpt", source=str(src))
    return {"config": {"vpt": dataclasses.asdict(vcfg)},
            "provenance": provenance({"command": "data import-vpt", "source": str(src)})}


def import_vpt(src: str | Path, out: str | Path, cfg: Any, *, progress: bool = True) -> ImportReport:
    """Import the VPT recordings under `src` into the dataset folder `out` (resumable)."""
    from tqdm import tqdm

    vcfg = vpt_config(cfg)
    src, root = Path(src), Path(out)
    ident = identity(vcfg)
    found = find_recordings(src)
    report = ImportReport(root=root, found=len(found.recordings))
    for rid, msg in found.unpaired:
        report.skip("unpaired", rid, msg)
    for rid, msg in found.duplicates:
        report.skip("duplicate_id", rid, msg)

    entries: dict[str, EpisodeInfo] = {}
    meta: dict[str, dict] = {}
    plan: dict[str, int] = {}
    runs: list[dict] = []
    if (root / MANIFEST_NAME).exists():
        manifest = load_manifest(root)
        if manifest["identity_hash"] != identity_hash(ident):
            diff = _diff(manifest["identity"], ident)
            raise DatasetError(f"dataset {str(root)!r} was built with a different configuration; import "
                               f"into a new folder or restore: {'; '.join(diff) or 'identity hash differs'}")
        runs = list(manifest.get("runs", []))
        section = manifest.get("vpt", {})
        plan = {str(k): int(v) for k, v in section.get("plan", {}).items()}
        for obj in manifest["episodes"]:
            info = EpisodeInfo.from_json(obj, str(root / MANIFEST_NAME))
            path = root / info.file
            if path.is_file() and path.stat().st_size == info.bytes and info.file in section.get("recordings", {}):
                entries[info.file] = info
                meta[info.file] = section["recordings"][info.file]
            else:
                warnings.warn(f"{str(path)!r} is listed but missing or resized; re-importing it", stacklevel=2)
    elif list((root / EPISODE_DIR).glob("*.npz")):
        raise DatasetError(f"{str(root)!r} holds episode files but no {MANIFEST_NAME}; refusing to mix "
                           f"them with a VPT import (use an empty folder)")

    selected = []
    for rec in found.recordings:
        if vcfg.subsets is not None and rec.subset not in vcfg.subsets:
            where = (f"subset {rec.subset}" if rec.subset is not None
                     else "no data/<major>.<minor>/ folder naming its subset")
            report.skip("excluded_subset", rec.id, f"recording {str(rec.video)!r}: {where}; "
                                                   f"vpt.subsets={vcfg.subsets}")
            continue
        selected.append(rec)
    if vcfg.max_recordings is not None:
        selected = selected[:vcfg.max_recordings]
    report.selected = len(selected)
    next_index = max(plan.values(), default=-1) + 1
    for rec in selected:  # id order: numbering does not depend on interruptions or workers
        if rec.id not in plan:
            plan[rec.id] = next_index
            next_index += 1
    done_ids = {m["id"] for m in meta.values()}
    report.kept = sum(rec.id in done_ids for rec in selected)
    todo = [rec for rec in selected if rec.id not in done_ids]
    if todo or not runs:
        runs.append(_run_record(cfg, vcfg, src))

    def flush():
        manifest = make_manifest(entries.values(), ident, runs)
        manifest["vpt"] = {"plan": plan, "recordings": {f: meta[f] for f in sorted(meta)},
                           "skipped": report.to_json()["skipped"], "report": report.counts()}
        write_manifest(root, manifest)

    flush()  # fixes identity and numbering before anything is written
    bar = tqdm(total=len(todo), unit="rec", desc="import vpt", disable=not progress or not todo, smoothing=0)
    t_start = last_flush = time.perf_counter()
    failure: RecordingError | None = None

    def done_one(result: dict):
        nonlocal last_flush, failure
        if result["status"] == "ok":
            info = EpisodeInfo(**result["entry"])
            entries[info.file] = info
            meta[info.file] = result["meta"]
            report.imported += 1
            report.frames += info.frames
            report.last_tick_unfilmed += result["meta"]["alignment"] == "last_tick_unfilmed"
        else:
            report.skip(result["reason"], result["id"], result["message"])
            if vcfg.on_error == "error" and result["reason"] in DATA_ERRORS and failure is None:
                failure = RecordingError(result["message"], result["reason"])
        bar.update(1)
        bar.set_postfix(frames_per_s=f"{report.frames / (time.perf_counter() - t_start):.0f}",
                        skipped=sum(len(v) for v in report.skipped.values()))
        if time.perf_counter() - last_flush > MANIFEST_EVERY_S:
            flush()
            last_flush = time.perf_counter()

    try:
        if vcfg.workers <= 1 or len(todo) <= 1:
            for rec in todo:
                done_one(import_recording(rec, plan[rec.id], str(root), vcfg))
                if failure is not None:
                    break
        else:
            _run_pool(vcfg, todo, plan, root, done_one, lambda: failure is not None)
    finally:
        flush()
        bar.close()
        atomic_write_json(root / REPORT_NAME, report.to_json())
    if failure is not None:
        raise failure
    report.dataset = Dataset.open(root)
    if progress:
        print(report.summary())
    return report


def _run_pool(cfg: VPTConfig, todo: list[Recording], plan: dict[str, int], root: Path, done_one,
              stop) -> None:
    """Import `todo` on spawned workers; stop submitting results' successors when `stop()`; a worker
    crash or bug fails the run after the running recordings finish (they are kept)."""
    pool = ProcessPoolExecutor(max_workers=min(cfg.workers, len(todo)), mp_context=get_context("spawn"))
    futures = {pool.submit(import_recording, rec, plan[rec.id], str(root), cfg): rec for rec in todo}
    error: BaseException | None = None
    try:
        pending = set(futures)
        while pending and error is None and not stop():
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                exc = fut.exception()
                if exc is None:
                    done_one(fut.result())
                elif error is None:
                    rec = futures[fut]
                    error = RuntimeError(f"import-vpt: recording {rec.id!r} ({str(rec.video)!r}) failed: "
                                         f"{type(exc).__name__}: {exc}")
                    error.__cause__ = exc
        for fut in pending:
            fut.cancel()
        for fut in pending:  # already running: finish and keep
            if not fut.cancelled() and fut.exception() is None:
                done_one(fut.result())
        if error is not None:
            raise error
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
