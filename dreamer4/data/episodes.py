"""Episode storage: one compressed `.npz` per episode, and a dataset folder with a manifest.

Episode file (a superset of `crafter.Recorder`'s episode layout, so tools that read Recorder
files read ours). `N = L + 1` rows: row 0 is the reset frame (action 0, reward 0, no events),
row t ≥ 1 holds the transition `frame t-1 --action[t]--> frame t` (Recorder's convention:
the action that *produced* frame t sits beside it).

    image               (N, H, W, 3) uint8
    action              (N,) int64          row 0 is a placeholder 0 (no action led to it)
    reward              (N,) float32        env reward received on entering frame t
    done                (N,) bool           True only on the last row if the env ended
                                            (death or env time limit); False if we truncated
    discount            (N,) float32        0 at death, else 1
    achievement_<name>  (N,) int32          cumulative achievement counts (Recorder)
    ainventory_<name>   (N,) int32          inventory (Recorder's key spelling, kept on purpose);
                                            row 0 is zeros, as Recorder writes it
    semantic            (N, A, A) uint8     optional (Recorder): internal world view
    player_pos          (N, 2) int64        optional (Recorder)
    action_keys         (N, K) bool         optional (VPT): the `keys` component of the
                                            `keyboard_mouse` action space (K = 23)
    action_mouse        (N,) int64          optional (VPT): its `mouse` component (121 classes)
    vpt_camera          (N, 2) float32      optional (VPT): camera degrees (pitch, yaw), unquantised
    vpt_null            (N,) bool           optional (VPT): null action (no key, mouse still)
    vpt_gui             (N,) bool           optional (VPT): a GUI is open at frame t
    events              (N, E) bool         ours: event e fired on entering frame t
    event_names         (E,) str            ours: column names of `events` (achievements)
    domain              () str              ours: 'overworld' | 'nether'
    seed                () int64            ours: world seed
    format_version      () int64            ours: `EPISODE_VERSION`

The optional arrays are `Episode.extras` (`EXTRA_KEYS`); `read_episode(..., extras=...)` reads
all, none or a named subset of them (the loader reads only the action components, never
`semantic`). A multi-component action is stored both ways: `action` keeps one integer per row
(VPT: the mouse class) so single-action readers still work, and the components sit beside it.

Everything loads with `allow_pickle=False`. Any problem with a file (not a zip, truncated, a bad
CRC, missing keys, wrong dtypes, inconsistent lengths, checksum or size mismatch against the
manifest) raises `EpisodeError` naming the file and what was expected.

Dataset folder:

    <root>/manifest.json         format + version, identity (what generated the data) and its
                                 hash, `runs` (the `run_record` of every collect run that wrote
                                 to the folder: config, config hash, provenance), counts, one entry
                                 per episode {file, index, seed, domain, length, split, sha256,
                                 bytes}
    <root>/episodes/*.npz        the episode files
    <root>/episodes/.*.tmp       half-written files of an interrupted writer (never read)

Choices:
- The manifest is the source of truth. `.npz` files it does not list are ignored with a
  `DatasetWarning` (they appear legitimately while a collect is running or was interrupted
  between writing an episode and listing it; the next collect run adopts them).
- `Dataset.open` is cheap: it checks the folder, the manifest and that every listed file exists
  with the listed byte size (a `stat`, which already catches truncation). SHA-256 checksums are
  verified lazily, on the first `read` of each episode, from the same bytes that are parsed (so
  verification costs no extra IO), or all at once with `verify=True` / `Dataset.verify()`.
- Dataset order (used e.g. for "the first episodes keep action labels") is by episode index
  (= world seed − base seed), then domain in `DOMAINS` order, so two domains interleave.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Literal

import numpy as np

from dreamer4.io import atomic_write_bytes, atomic_write_json

EPISODE_VERSION = 1
MANIFEST_FORMAT = "dreamer4-episodes"
MANIFEST_VERSION = 1
MANIFEST_NAME = "manifest.json"
EPISODE_DIR = "episodes"
DOMAINS = ("overworld", "nether")
SPLITS = ("train", "holdout")

# Per-step arrays that every episode file has (besides the achievement_/ainventory_ columns).
_STEP_KEYS = ("image", "action", "reward", "done", "discount", "events")
_META_KEYS = ("event_names", "domain", "seed", "format_version")
# Optional per-step arrays (`Episode.extras`): dtype and trailing shape (None = any size) of each
# one with a fixed layout; semantic / player_pos are Recorder's and only length-checked (written as
# given, so Crafter files stay byte-identical). Action components come in pairs (ACTION_EXTRAS).
_EXTRA_LAYOUT: dict[str, tuple[type, tuple[int | None, ...]]] = {
    "action_keys": (np.bool_, (None,)),
    "action_mouse": (np.int64, ()),
    "vpt_camera": (np.float32, (2,)),
    "vpt_null": (np.bool_, ()),
    "vpt_gui": (np.bool_, ()),
}
EXTRA_KEYS = ("semantic", "player_pos", *_EXTRA_LAYOUT)
ACTION_EXTRAS = ("action_keys", "action_mouse")  # the keyboard_mouse components: both or neither


class DatasetError(ValueError):
    """A dataset folder or its manifest is unusable; the message names the path."""


class EpisodeError(DatasetError):
    """One episode file is unusable; the message names the file and what was expected."""


class DatasetWarning(UserWarning):
    """A dataset folder holds something the manifest does not explain (ignored)."""


# --------------------------------------------------------------------------- episodes


@dataclass
class Episode:
    """One recorded episode; `N = len(self)` rows = reset frame + one row per step."""

    image: np.ndarray  # (N, H, W, 3) uint8
    action: np.ndarray  # (N,) int64
    reward: np.ndarray  # (N,) float32
    done: np.ndarray  # (N,) bool
    discount: np.ndarray  # (N,) float32
    events: np.ndarray  # (N, E) bool
    achievements: np.ndarray  # (N, E) int32 cumulative counts, columns = event_names
    inventory: np.ndarray  # (N, I) int32, columns = inventory_names
    event_names: tuple[str, ...]
    inventory_names: tuple[str, ...]
    domain: str
    seed: int
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # optional arrays, keys in EXTRA_KEYS

    def __len__(self) -> int:
        return int(self.image.shape[0])

    @property
    def length(self) -> int:
        """Number of env steps (the manifest's `length`): rows minus the reset frame."""
        return len(self) - 1

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The file layout (see module docstring)."""
        out = {
            "image": np.asarray(self.image, np.uint8),
            "action": np.asarray(self.action, np.int64),
            "reward": np.asarray(self.reward, np.float32),
            "done": np.asarray(self.done, bool),
            "discount": np.asarray(self.discount, np.float32),
            "events": np.asarray(self.events, bool),
            "event_names": np.asarray(self.event_names, dtype=np.str_),
            "domain": np.asarray(self.domain, dtype=np.str_),
            "seed": np.asarray(self.seed, np.int64),
            "format_version": np.asarray(EPISODE_VERSION, np.int64),
        }
        for j, name in enumerate(self.event_names):
            out[f"achievement_{name}"] = np.asarray(self.achievements[:, j], np.int32)
        for j, name in enumerate(self.inventory_names):
            out[f"ainventory_{name}"] = np.asarray(self.inventory[:, j], np.int32)
        present = [k for k in ACTION_EXTRAS if k in self.extras]
        if present and len(present) != len(ACTION_EXTRAS):
            raise ValueError(f"episode extras {present} without {sorted(set(ACTION_EXTRAS) - set(present))}: "
                             f"action components are stored together")
        for key, value in self.extras.items():
            if key not in EXTRA_KEYS:
                raise ValueError(f"unknown episode extra {key!r}; valid: {', '.join(EXTRA_KEYS)}")
            layout = _EXTRA_LAYOUT.get(key)
            out[key] = np.asarray(value) if layout is None else np.asarray(value, layout[0])
        _check_arrays(out, "<episode being written>")
        return out


def episode_bytes(ep: Episode) -> bytes:
    """Serialise an episode to compressed `.npz` bytes (what `np.savez_compressed` writes, but
    with fixed zip timestamps, so equal episodes give equal bytes and equal checksums)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key, value in ep.to_arrays().items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, value, allow_pickle=False)
    return buf.getvalue()


def write_episode(path: str | Path, ep: Episode) -> str:
    """Atomically write `ep` to `path`; returns the file's sha256 hex digest."""
    data = episode_bytes(ep)
    atomic_write_bytes(path, data)
    return hashlib.sha256(data).hexdigest()


def _wanted_extras(extras: bool | Iterable[str]) -> frozenset[str]:
    if isinstance(extras, bool):
        return frozenset(EXTRA_KEYS) if extras else frozenset()
    wanted = frozenset(extras)
    unknown = sorted(wanted - set(EXTRA_KEYS))
    if unknown:
        raise ValueError(f"unknown episode extras {unknown}; valid: {', '.join(EXTRA_KEYS)}")
    return wanted


def read_episode(path: str | Path, *, extras: bool | Iterable[str] = True,
                 data: bytes | None = None) -> Episode:
    """Load and validate one episode file (`data`: its bytes, if already read). `extras`: read
    every optional array (True), none (False) or the named ones; the others are not decompressed."""
    path = Path(path)
    wanted = _wanted_extras(extras)
    if data is None:
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise EpisodeError(f"episode file {str(path)!r} does not exist") from None
        except OSError as e:
            raise EpisodeError(f"episode file {str(path)!r} cannot be read: {e}") from None
    try:
        npz = np.load(io.BytesIO(data), allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise ValueError(f"a single .npy array {getattr(npz, 'shape', '')}, not an .npz archive")
        with npz:
            arrays = {k: npz[k] for k in npz.files if k in wanted or k not in EXTRA_KEYS}
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError) as e:
        # BadZipFile: not a zip / truncated central directory; zlib.error / EOFError: corrupt or
        # cut deflate stream; ValueError: object arrays (pickle refused) or bad .npy headers.
        raise EpisodeError(
            f"episode file {str(path)!r} is corrupt or truncated (expected a complete .npz "
            f"archive written by write_episode): {type(e).__name__}: {e}") from None
    _check_arrays(arrays, str(path))
    names = tuple(str(n) for n in arrays["event_names"])
    inv_names = tuple(sorted(k[len("ainventory_"):] for k in arrays if k.startswith("ainventory_")))
    n = arrays["image"].shape[0]
    inventory = (np.stack([arrays[f"ainventory_{k}"] for k in inv_names], 1) if inv_names
                 else np.zeros((n, 0), np.int32))
    return Episode(
        image=arrays["image"],
        action=arrays["action"].astype(np.int64, copy=False),
        reward=arrays["reward"].astype(np.float32, copy=False),
        done=arrays["done"],
        discount=arrays["discount"].astype(np.float32, copy=False),
        events=arrays["events"],
        achievements=np.stack([arrays[f"achievement_{k}"] for k in names], 1).astype(np.int32)
        if names else np.zeros((n, 0), np.int32),
        inventory=inventory.astype(np.int32, copy=False),
        event_names=names,
        inventory_names=inv_names,
        domain=str(arrays["domain"]),
        seed=int(arrays["seed"]),
        extras={k: arrays[k] for k in EXTRA_KEYS if k in arrays},
    )


def _check_arrays(arrays: dict[str, np.ndarray], where: str) -> None:
    """Validate an episode's arrays (file layout); raise `EpisodeError` naming `where`."""

    def fail(msg: str):
        raise EpisodeError(f"episode file {where!r}: {msg}")

    missing = [k for k in (*_STEP_KEYS, *_META_KEYS) if k not in arrays]
    if missing:
        fail(f"missing keys {missing}; an episode needs {list(_STEP_KEYS + _META_KEYS)}")
    version = int(arrays["format_version"])
    if version != EPISODE_VERSION:
        fail(f"format_version {version}, expected {EPISODE_VERSION}")
    image = arrays["image"]
    if image.dtype != np.uint8 or image.ndim != 4 or image.shape[-1] != 3:
        fail(f"'image' must be uint8 (N, H, W, 3), got {image.dtype} {image.shape}")
    n = image.shape[0]
    if n < 1:
        fail("'image' is empty; an episode has at least its reset frame")
    names = arrays["event_names"]
    if names.ndim != 1 or names.dtype.kind != "U":
        fail(f"'event_names' must be a 1-d string array, got {names.dtype} {names.shape}")
    missing = [f"achievement_{k}" for k in names if f"achievement_{k}" not in arrays]
    if missing:
        fail(f"missing keys {missing} (one achievement_<name> column per event name)")
    for key in ("domain", "seed"):
        if arrays[key].ndim != 0:
            fail(f"{key!r} must be a scalar, got shape {arrays[key].shape}")
    if arrays["domain"].dtype.kind != "U" or str(arrays["domain"]) not in DOMAINS:
        fail(f"'domain' must be one of {DOMAINS}, got {arrays['domain']!r}")
    if arrays["seed"].dtype.kind not in "iu":
        fail(f"'seed' must be an integer, got {arrays['seed'].dtype}")
    expect_dtype = {"action": "iu", "reward": "f", "discount": "f", "done": "b", "events": "b"}
    for key, kinds in expect_dtype.items():
        if arrays[key].dtype.kind not in kinds:
            fail(f"{key!r} has dtype {arrays[key].dtype}; expected kind {kinds!r}")
    if arrays["events"].shape != (n, len(names)):
        fail(f"'events' has shape {arrays['events'].shape}, expected {(n, len(names))} "
             f"(rows of 'image' × len(event_names))")
    per_step = [k for k in arrays if k not in _META_KEYS and k != "events"]
    bad = {k: arrays[k].shape for k in per_step if arrays[k].ndim < 1 or arrays[k].shape[0] != n}
    if bad:
        fail(f"inconsistent lengths: 'image' has {n} rows but {bad}")
    for key, (dtype, trailing) in _EXTRA_LAYOUT.items():
        if key not in arrays:
            continue
        value, kind = arrays[key], np.dtype(dtype).kind
        kinds = "iu" if kind in "iu" else kind
        shape_ok = value.ndim == 1 + len(trailing) and all(
            want is None or have == want for have, want in zip(value.shape[1:], trailing))
        if value.dtype.kind not in kinds or not shape_ok:
            want = ", ".join(["N", *("K" if t is None else str(t) for t in trailing)])
            fail(f"{key!r} must be {np.dtype(dtype).name} ({want}), got {value.dtype} {value.shape}")
    if n > 1 and arrays["done"][:-1].any():
        fail("'done' is set before the last row (an episode ends at its first done)")


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# --------------------------------------------------------------------------- dataset


@dataclass(frozen=True)
class EpisodeInfo:
    """One manifest entry."""

    file: str  # relative to the dataset root
    index: int  # episode number within its domain (world seed = base seed + index)
    seed: int
    domain: str
    length: int  # env steps (rows - 1)
    split: Literal["train", "holdout"]
    sha256: str
    bytes: int

    @property
    def frames(self) -> int:
        return self.length + 1

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, obj: Any, where: str) -> "EpisodeInfo":
        names = [f.name for f in dataclasses.fields(cls)]
        if not isinstance(obj, dict) or set(obj) != set(names):
            raise DatasetError(f"{where}: manifest entry {obj!r} must have exactly the keys {names}")
        info = cls(**obj)
        if info.split not in SPLITS or info.domain not in DOMAINS:
            raise DatasetError(f"{where}: entry {info.file!r} has split {info.split!r} / domain "
                               f"{info.domain!r}; expected split in {SPLITS}, domain in {DOMAINS}")
        return info


def order_key(info: EpisodeInfo) -> tuple[int, int]:
    """Dataset order: by episode index, then domain (domains interleave)."""
    return info.index, DOMAINS.index(info.domain)


def make_manifest(episodes: Iterable[EpisodeInfo], identity: dict, runs: list[dict]) -> dict:
    """The manifest for `episodes`; `runs` are the `run_record`s of the runs that wrote it."""
    eps = sorted(episodes, key=order_key)
    counts: dict[str, Any] = {"episodes": len(eps), "steps": sum(e.length for e in eps)}
    for split in SPLITS:
        counts[split] = sum(e.split == split for e in eps)
    counts["by_domain"] = {
        d: {s: sum(e.domain == d and e.split == s for e in eps) for s in SPLITS}
        for d in DOMAINS if any(e.domain == d for e in eps)
    }
    return {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "identity": identity,
        "identity_hash": identity_hash(identity),
        "runs": runs,
        "counts": counts,
        "episodes": [e.to_json() for e in eps],
    }


def identity_hash(identity: dict) -> str:
    blob = json.dumps(identity, sort_keys=True, separators=(",", ":"), default=list)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def write_manifest(root: str | Path, manifest: dict) -> None:
    atomic_write_json(Path(root) / MANIFEST_NAME, manifest)


def episode_file(domain: str, index: int) -> str:
    """Relative path of episode `index` of `domain` inside a dataset folder."""
    return f"{EPISODE_DIR}/{domain}-{index:06d}.npz"


def write_dataset(root: str | Path, episodes: Iterable[Episode], splits: Iterable[str],
                  identity: dict, runs: list[dict] = ()) -> "Dataset":
    """Write a complete dataset folder from in-memory episodes (derived or synthetic data);
    episodes are numbered per domain in the given order. `collect` builds folders incrementally."""
    root = Path(root)
    infos, counter = [], {d: 0 for d in DOMAINS}
    for ep, split in zip(episodes, splits, strict=True):
        index = counter[ep.domain]
        counter[ep.domain] += 1
        rel = episode_file(ep.domain, index)
        digest = write_episode(root / rel, ep)
        infos.append(EpisodeInfo(file=rel, index=index, seed=ep.seed, domain=ep.domain, length=ep.length,
                                 split=split, sha256=digest, bytes=(root / rel).stat().st_size))
    write_manifest(root, make_manifest(infos, identity, list(runs)))
    return Dataset.open(root)


def load_manifest(root: str | Path) -> dict:
    """Read and structurally validate `<root>/manifest.json`."""
    root = Path(root)
    path = root / MANIFEST_NAME
    if not root.is_dir():
        raise DatasetError(f"dataset folder {str(root)!r} does not exist "
                           f"(collect one with `dreamer4 data collect --out {root}`)")
    if not path.is_file():
        raise DatasetError(f"dataset folder {str(root)!r} has no {MANIFEST_NAME} "
                           f"(not a dataset, or its collection never listed an episode)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{str(path)!r} is not valid JSON: {e}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise DatasetError(f"{str(path)!r} is not a {MANIFEST_FORMAT!r} manifest")
    if manifest.get("version") != MANIFEST_VERSION:
        raise DatasetError(f"{str(path)!r} has manifest version {manifest.get('version')!r}; "
                           f"this code reads version {MANIFEST_VERSION}")
    for key in ("identity", "identity_hash", "episodes"):
        if key not in manifest:
            raise DatasetError(f"{str(path)!r} lacks the key {key!r}")
    if not isinstance(manifest["episodes"], list):
        raise DatasetError(f"{str(path)!r}: 'episodes' must be a list")
    return manifest


class Dataset:
    """A validated dataset folder; episodes in dataset order (`order_key`)."""

    def __init__(self, root: Path, manifest: dict, episodes: list[EpisodeInfo]):
        self.root = root
        self.manifest = manifest
        self.episodes = episodes
        self._verified: set[str] = set()

    @classmethod
    def open(cls, root: str | Path, *, verify: bool = False) -> "Dataset":
        """Open `root`; cheap checks now, checksums lazily on first read (or all if `verify`)."""
        root = Path(root)
        manifest = load_manifest(root)
        where = str(root / MANIFEST_NAME)
        episodes = [EpisodeInfo.from_json(e, where) for e in manifest["episodes"]]
        seen: set[str] = set()
        for info in episodes:
            if info.file in seen:
                raise DatasetError(f"{where}: episode file {info.file!r} is listed twice")
            seen.add(info.file)
            path = root / info.file
            if not path.is_file():
                raise DatasetError(f"{where} lists {info.file!r}, but {str(path)!r} does not exist")
            size = path.stat().st_size
            if size != info.bytes:
                raise EpisodeError(f"episode file {str(path)!r} has {size} bytes, the manifest "
                                   f"expects {info.bytes} (truncated or replaced)")
        extra = sorted(p.relative_to(root).as_posix() for p in (root / EPISODE_DIR).glob("*.npz")
                       if p.relative_to(root).as_posix() not in seen)
        if extra:
            warnings.warn(f"dataset {str(root)!r}: {len(extra)} episode file(s) not listed in "
                          f"{MANIFEST_NAME} are ignored: {extra[:5]}{' ...' if len(extra) > 5 else ''}",
                          DatasetWarning, stacklevel=2)
        ds = cls(root, manifest, sorted(episodes, key=order_key))
        if verify:
            ds.verify()
        return ds

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        c = self.manifest.get("counts", {})
        return (f"Dataset({str(self.root)!r}, episodes={len(self)}, train={c.get('train')}, "
                f"holdout={c.get('holdout')}, steps={c.get('steps')})")

    @property
    def identity(self) -> dict:
        return self.manifest["identity"]

    def select(self, split: str | None = None, domains: Iterable[str] | None = None) -> list[EpisodeInfo]:
        """Episodes of `split` (None = all) and `domains` (None = all), in dataset order."""
        if split is not None and split not in SPLITS:
            raise DatasetError(f"unknown split {split!r}; valid: {', '.join(SPLITS)}")
        doms = None if domains is None else set(domains)
        return [e for e in self.episodes
                if (split is None or e.split == split) and (doms is None or e.domain in doms)]

    def read_bytes(self, info: EpisodeInfo) -> bytes:
        """The file's bytes, checked against the manifest's size and (once) its sha256."""
        path = self.root / info.file
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise DatasetError(f"{str(self.root / MANIFEST_NAME)} lists {info.file!r}, but "
                               f"{str(path)!r} does not exist") from None
        if info.file not in self._verified:
            digest = hashlib.sha256(data).hexdigest()
            if len(data) != info.bytes or digest != info.sha256:
                raise EpisodeError(
                    f"episode file {str(path)!r} fails its checksum: sha256 {digest[:16]}… "
                    f"({len(data)} bytes), manifest expects {info.sha256[:16]}… ({info.bytes} bytes)")
            self._verified.add(info.file)
        return data

    def read(self, info: EpisodeInfo | int, *, extras: bool | Iterable[str] = False) -> Episode:
        """Load one episode (by entry or position in `self.episodes`) and check it matches;
        `extras` as in `read_episode` (default: none)."""
        if isinstance(info, int):
            info = self.episodes[info]
        path = self.root / info.file
        ep = read_episode(path, extras=extras, data=self.read_bytes(info))
        if ep.length != info.length or ep.seed != info.seed or ep.domain != info.domain:
            raise EpisodeError(
                f"episode file {str(path)!r} holds length={ep.length}, seed={ep.seed}, "
                f"domain={ep.domain!r}; the manifest expects length={info.length}, "
                f"seed={info.seed}, domain={info.domain!r}")
        return ep

    def verify(self) -> None:
        """Check every listed file's sha256 now (raises `EpisodeError` on the first mismatch)."""
        for info in self.episodes:
            if info.file in self._verified:
                continue
            digest = sha256_file(self.root / info.file)
            if digest != info.sha256:
                raise EpisodeError(
                    f"episode file {str(self.root / info.file)!r} fails its checksum: sha256 "
                    f"{digest[:16]}…, manifest expects {info.sha256[:16]}…")
            self._verified.add(info.file)
