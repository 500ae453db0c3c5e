"""OpenAI VPT contractor recordings (real Minecraft): reader, action encoding, tasks, splits (frame
layout and video decoding: `dreamer4.data.vpt_frames`).

A VPT recording is a 5-minute chunk: `<id>.mp4` (20 FPS, 640×360) plus `<id>.jsonl` with one JSON
object per tick. Paper appendix A "Minecraft VPT" and §4.1 "Implementation" fix how it becomes
model input; `dreamer4.data.vpt_import` writes it in the suite's episode format. Dimension letters:
T ticks (jsonl lines), N episode rows (= video frames), K = 23 keys.

Actions (paper: "keyboard actions as 23 binary distributions and mouse actions as a categorical
with 121 classes using foveated discretization"):
- **Keys.** `KEYS` = the 23 buttons of VPT's MineRL-1.0 human action space (its `agent.py` action
  space minus `camera`): the 20 keyboard bindings of VPT's jsonl→action table plus the 3 mouse
  buttons. That is how the paper's 23 arises from VPT's key set; every other key the recorder
  logged (chat, F3, tab, ...) is ignored, as VPT does, and reported per recording (`unmapped_keys`).
- **Mouse.** Mouse counts → degrees with MineRL's sensitivity (`CAMERA_SCALER` = 360/2400 °/count),
  camera = (pitch, yaw) = (dy, dx)·scaler (VPT's order), clipped to ±`CAMERA_MAXVAL` = 10°,
  μ-law companded (μ = 10) and quantised with bin size 2 → 11 bins per axis, finest near zero
  ("foveated"). Class = pitch_bin·11 + yaw_bin, VPT's enumeration, so 60 is "no camera move".
- **VPT's recording fixes**, re-implemented: attack held down from the first tick until really
  pressed is removed ("stuck attack"); a hotbar change without a key press (scroll wheel) sets
  that hotbar key; with a GUI open, mouse counts are rescaled per data version (VPT's
  version table; the version is the recording's `data/<major>.<minor>/` folder, 1.0 if unknown).
- **Null actions** (no key, camera in the null bin) are kept: the world model needs real 20 FPS
  time. VPT drops them for behaviour cloning; the `vpt_null` column lets a BC loss do the same.

Frames and ticks (the known off-by-one): tick t pairs with frame t (the frame the player saw, then
acted), so frame t+1 shows the effect of tick t. A recording's video holds T+1 frames (one after
the last tick) or exactly T (the last tick's effect is not filmed); both are accepted (MineStudio's
VPT converter accepts the same two). Any other count is a `MismatchError`: the importer skips or
fails, never truncates quietly. Episode rows
follow `crafter.Recorder`: row r = frame r; its action = tick r-1 (row 0: no action); its
snapshot fields (GUI, cursor, inventory, stats) = tick r (the last tick for an extra final frame).
With a GUI open the recorder did not capture the OS cursor; like VPT we draw one (our own 16×16
glyph) at (mouse.x, mouse.y)·frame_height/720 of tick r.

Events → tasks: `stats` holds session-cumulative counters `minecraft.<stat>:minecraft.<item>`. The
first tick with non-empty stats is the baseline (carried over from earlier chunks of the session,
never events); afterwards an event of (stat, item) fires at the tick a counter rises (a counter
that first appears later rose from 0). `TASK_RULES` maps them to the 20 tasks of `tab:mc_tasks`.

Domain split (appendix A): a recording with any item event (mine/craft/use/pickup/drop/break) of
a Nether/End item (`NETHER_END_ITEMS`, deliberately inclusive) is 'nether', else 'overworld'.
Subsets 6–7 (long free play) are not eligible for that split (`SPLIT_SUBSETS`); import them into
the general dataset only (`vpt.subsets`; the section is `dreamer4.config.VPTConfig`, re-exported
here). Train/holdout: 90/10 by 5-minute chunk, from a hash of the chunk id (the recording id minus
a `.chunk_NNN`-style suffix of re-cut files), so it never splits a chunk and never changes when a
dataset grows.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import math
import re
import typing
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from dreamer4.config import VPTConfig, VPTSubset  # noqa: F401  (VPTConfig: re-exported)
from dreamer4.envs.tasks import MILESTONE_NAMES, PAPER_TASKS

FPS = 20
NATIVE_HEIGHT, NATIVE_WIDTH = 360, 640
GUI_REFERENCE_HEIGHT = 720  # jsonl mouse.x / mouse.y are in a 720-pixel-high GUI space (VPT)

# VPT subsets ("data/6.xx" ... "data/10.xx"); 6–7 are long free play, excluded from the domain split.
SUBSETS = (6, 7, 8, 9, 10)
assert SUBSETS == typing.get_args(VPTSubset), "config.VPTSubset must list the VPT subsets"
SPLIT_SUBSETS = (8, 9, 10)


class RecordingError(ValueError):
    """A recording cannot be imported; the message names the file. `reason` is its report bucket:
    'corrupt_jsonl', 'corrupt_video', 'frame_tick_mismatch', 'fps', 'resolution'."""

    def __init__(self, message: str, reason: str = "corrupt_video"):
        super().__init__(message)
        self.reason = reason

    def __reduce__(self):  # keep `reason` across process boundaries
        return type(self), (str(self), self.reason)


class MismatchError(RecordingError):
    """Video frames and jsonl ticks disagree beyond the known off-by-one."""

    def __init__(self, message: str, reason: str = "frame_tick_mismatch"):
        super().__init__(message, reason)


# --------------------------------------------------------------------------- keys

# The 23 binary action variables, in the order of the `keys` component of the `keyboard_mouse`
# action space: movement, mouse buttons, item/GUI keys, hotbar.
KEYS: tuple[str, ...] = (
    "forward", "back", "left", "right", "jump", "sneak", "sprint",
    "attack", "use", "pickItem",
    "drop", "swapHands", "inventory", "ESC",
    *(f"hotbar.{i}" for i in range(1, 10)),
)
KEY_INDEX = {k: i for i, k in enumerate(KEYS)}
# jsonl keyboard names (Minecraft's default bindings, as VPT's recorder logs them) → key.
KEYBOARD: dict[str, str] = {
    "key.keyboard.w": "forward", "key.keyboard.s": "back",
    "key.keyboard.a": "left", "key.keyboard.d": "right",
    "key.keyboard.space": "jump", "key.keyboard.left.shift": "sneak",
    "key.keyboard.left.control": "sprint", "key.keyboard.q": "drop",
    "key.keyboard.f": "swapHands", "key.keyboard.e": "inventory",
    "key.keyboard.escape": "ESC",
    **{f"key.keyboard.{i}": f"hotbar.{i}" for i in range(1, 10)},
}
MOUSE_BUTTONS: dict[int, str] = {0: "attack", 1: "use", 2: "pickItem"}  # jsonl mouse.buttons ids
_KEY_TO_JSONL = {v: k for k, v in KEYBOARD.items()}
_KEY_TO_BUTTON = {v: k for k, v in MOUSE_BUTTONS.items()}
assert len(KEYS) == 23 and set(KEYS) == set(KEYBOARD.values()) | set(MOUSE_BUTTONS.values())

# With a GUI open, VPT rescales mouse counts for these recorder versions (others: 1.0).
GUI_MOUSE_SCALE: dict[str, float] = {"5.7": 0.5, "5.8": 0.5, "6.7": 2.0, "6.8": 2.0, "6.9": 2.0}


def keys_to_vector(names: Iterable[str]) -> np.ndarray:
    """Key names (`KEYS`) → (23,) bool."""
    vec = np.zeros(len(KEYS), bool)
    for name in names:
        if name not in KEY_INDEX:
            raise ValueError(f"unknown key {name!r}; keys: {', '.join(KEYS)}")
        vec[KEY_INDEX[name]] = True
    return vec


def vector_to_keys(vec: np.ndarray) -> tuple[str, ...]:
    """(23,) bool → pressed key names, in `KEYS` order."""
    vec = np.asarray(vec)
    assert vec.shape == (len(KEYS),), f"key vector must have shape ({len(KEYS)},), got {vec.shape}"
    return tuple(k for k, on in zip(KEYS, vec) if on)


# --------------------------------------------------------------------------- camera

CAMERA_SCALER = 360.0 / 2400.0  # degrees per mouse count (MineRL's sensitivity constant)
CAMERA_MAXVAL = 10.0  # degrees; larger moves are clipped
CAMERA_BINSIZE = 2.0  # bin width in μ-law space (average bin size, in degrees)
CAMERA_MU = 10.0
CAMERA_BINS = int(2 * CAMERA_MAXVAL / CAMERA_BINSIZE) + 1  # 11 per axis
MOUSE_CLASSES = CAMERA_BINS * CAMERA_BINS  # 121
NULL_BIN = CAMERA_BINS // 2  # 5: no movement
NULL_MOUSE = NULL_BIN * CAMERA_BINS + NULL_BIN  # 60


def mu_law(x: np.ndarray) -> np.ndarray:
    """Degrees → companded degrees in [−maxval, maxval]: fine steps near zero (foveated)."""
    x = np.clip(np.asarray(x, np.float64), -CAMERA_MAXVAL, CAMERA_MAXVAL) / CAMERA_MAXVAL
    return np.sign(x) * np.log1p(CAMERA_MU * np.abs(x)) / math.log1p(CAMERA_MU) * CAMERA_MAXVAL


def inverse_mu_law(y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, np.float64) / CAMERA_MAXVAL
    return np.sign(y) * np.expm1(np.abs(y) * math.log1p(CAMERA_MU)) / CAMERA_MU * CAMERA_MAXVAL


def camera_to_bins(camera: np.ndarray) -> np.ndarray:
    """(..., 2) degrees (pitch, yaw) → (..., 2) int64 bins in [0, 10]."""
    return np.rint((mu_law(camera) + CAMERA_MAXVAL) / CAMERA_BINSIZE).astype(np.int64)


def bins_to_camera(bins: np.ndarray) -> np.ndarray:
    """(..., 2) bins → (..., 2) degrees: the bin centre (exactly re-quantises to the same bin)."""
    return inverse_mu_law(np.asarray(bins, np.float64) * CAMERA_BINSIZE - CAMERA_MAXVAL)


def bins_to_class(bins: np.ndarray) -> np.ndarray:
    bins = np.asarray(bins, np.int64)
    return bins[..., 0] * CAMERA_BINS + bins[..., 1]


def class_to_bins(cls: np.ndarray) -> np.ndarray:
    cls = np.asarray(cls, np.int64)
    return np.stack([cls // CAMERA_BINS, cls % CAMERA_BINS], -1)


def camera_to_class(camera: np.ndarray) -> np.ndarray:
    """(..., 2) degrees → (...,) mouse class in [0, 121)."""
    return bins_to_class(camera_to_bins(camera))


# --------------------------------------------------------------------------- tick actions


@dataclass
class TickActions:
    """Per-tick actions of one recording (T ticks)."""

    keys: np.ndarray  # (T, 23) bool
    camera: np.ndarray  # (T, 2) float32 degrees (pitch, yaw), unclipped
    mouse: np.ndarray  # (T,) int64 class
    null: np.ndarray  # (T,) bool: no key and camera in the null bin
    unmapped_keys: tuple[str, ...] = ()  # jsonl key names outside KEYBOARD that were pressed


def encode_ticks(ticks: Sequence[dict], *, version: str | None = None,
                 fix_stuck_attack: bool = True) -> TickActions:
    """jsonl ticks (validated by `read_ticks`) → the paper's key and mouse variables per tick."""
    n = len(ticks)
    keys = np.zeros((n, len(KEYS)), bool)
    camera = np.zeros((n, 2), np.float64)
    unmapped: set[str] = set()
    gui_scale = GUI_MOUSE_SCALE.get(version or "", 1.0)
    stuck = bool(fix_stuck_attack and n and ticks[0]["mouse"].get("newButtons") == [0])
    last_hotbar = ticks[0].get("hotbar") if n else None  # VPT starts from slot 0; we from tick 0
    for t, tick in enumerate(ticks):
        mouse = tick["mouse"]
        if stuck and t > 0 and 0 in (mouse.get("newButtons") or ()):
            stuck = False  # the player really pressed attack: from here on it counts
        for name in tick["keyboard"]["keys"]:
            if name in KEYBOARD:
                keys[t, KEY_INDEX[KEYBOARD[name]]] = True
            else:
                unmapped.add(name)
        for button in mouse["buttons"]:
            if button in MOUSE_BUTTONS and not (stuck and button == 0):
                keys[t, KEY_INDEX[MOUSE_BUTTONS[button]]] = True
        hotbar = tick.get("hotbar", last_hotbar)
        if hotbar is not None and hotbar != last_hotbar and 0 <= hotbar <= 8:
            keys[t, KEY_INDEX[f"hotbar.{hotbar + 1}"]] = True  # scroll-wheel change, not logged as a key
        last_hotbar = hotbar
        scale = CAMERA_SCALER * (gui_scale if tick.get("isGuiOpen") else 1.0)
        camera[t] = (mouse["dy"] * scale, mouse["dx"] * scale)
    mouse_cls = camera_to_class(camera)
    null = ~keys.any(1) & (mouse_cls == NULL_MOUSE)
    return TickActions(keys, camera.astype(np.float32), mouse_cls, null, tuple(sorted(unmapped)))


def decode_action(keys: np.ndarray, mouse: int) -> dict:
    """Inverse mapping: (23,) keys + mouse class → a jsonl-style tick (keyboard keys, mouse dx/dy in
    counts, buttons) plus `camera` in degrees, the bin centre. `encode_ticks([decode_action(k, m)])`
    gives back (k, m) — hotbar keys included, since a decoded tick carries no `hotbar` field."""
    names = vector_to_keys(keys)
    pitch, yaw = bins_to_camera(class_to_bins(int(mouse)))
    return {
        "keyboard": {"keys": [_KEY_TO_JSONL[k] for k in names if k in _KEY_TO_JSONL]},
        "mouse": {"dx": float(yaw / CAMERA_SCALER), "dy": float(pitch / CAMERA_SCALER),
                  "buttons": [_KEY_TO_BUTTON[k] for k in names if k in _KEY_TO_BUTTON]},
        "camera": [float(pitch), float(yaw)],
    }


def to_minerl(keys: np.ndarray, mouse: int) -> dict[str, Any]:
    """(23,) keys + mouse class → a MineRL-1.0 env action dict ({key: 0/1, 'camera': [pitch, yaw]}),
    for playing a policy in MineRL."""
    action: dict[str, Any] = {k: int(bool(v)) for k, v in zip(KEYS, np.asarray(keys))}
    action["camera"] = bins_to_camera(class_to_bins(int(mouse))).astype(np.float32)
    return action


# --------------------------------------------------------------------------- jsonl


def read_ticks(path: str | Path) -> list[dict]:
    """Parse and validate a recording's `.jsonl` (one object per tick). Required per tick:
    `mouse.{dx, dy, buttons}` and `keyboard.keys`; optional: `mouse.{newButtons, x, y}`,
    `isGuiOpen`, `hotbar`, `stats`, `inventory`. Errors name the file and line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise RecordingError(f"actions file {str(path)!r} cannot be read: {e}", "corrupt_jsonl") from None
    ticks = []
    lines = text.splitlines()
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{str(path)!r} line {lineno}"
        try:
            tick = json.loads(line)
        except json.JSONDecodeError as e:
            cut = " (the file ends mid-line: truncated?)" if lineno == len(lines) else ""
            raise RecordingError(f"actions file {where} is not valid JSON{cut}: {e}", "corrupt_jsonl") from None
        _check_tick(tick, where)
        ticks.append(tick)
    if not ticks:
        raise RecordingError(f"actions file {str(path)!r} holds no ticks", "corrupt_jsonl")
    return ticks


def _check_tick(tick: Any, where: str) -> None:
    def fail(msg):
        raise RecordingError(f"actions file {where}: {msg}", "corrupt_jsonl")

    if not isinstance(tick, dict):
        fail(f"expected a JSON object per tick, got {type(tick).__name__}")
    mouse, keyboard = tick.get("mouse"), tick.get("keyboard")
    if not isinstance(mouse, dict) or not isinstance(keyboard, dict):
        fail("a tick needs 'mouse' and 'keyboard' objects")
    for key in ("dx", "dy"):
        if isinstance(mouse.get(key), bool) or not isinstance(mouse.get(key), (int, float)):
            fail(f"'mouse.{key}' must be a number, got {mouse.get(key)!r}")
    if not isinstance(mouse.get("buttons"), list):
        fail(f"'mouse.buttons' must be a list, got {mouse.get('buttons')!r}")
    if not isinstance(keyboard.get("keys"), list) or not all(isinstance(k, str) for k in keyboard["keys"]):
        fail(f"'keyboard.keys' must be a list of key names, got {keyboard.get('keys')!r}")
    if "stats" in tick and not isinstance(tick["stats"], (dict, type(None))):
        fail(f"'stats' must be an object, got {type(tick['stats']).__name__}")
    hotbar = tick.get("hotbar")
    if hotbar is not None and (isinstance(hotbar, bool) or not isinstance(hotbar, int) or not 0 <= hotbar <= 8):
        fail(f"'hotbar' must be a slot number 0-8, got {hotbar!r}")


# --------------------------------------------------------------------------- events and tasks


# VPT/MineRL stat names; the modern Minecraft spellings are accepted as aliases.
STAT_ALIASES = {"mined": "mine_block", "crafted": "craft_item", "used": "use_item",
                "picked_up": "pickup", "dropped": "drop", "broken": "break_item"}


def parse_stat(key: str) -> tuple[str, str]:
    """'minecraft.mine_block:minecraft.oak_log' → ('mine_block', 'oak_log'). '' stat if no ':'."""
    stat, sep, item = key.partition(":")
    if not sep:
        return "", key
    stat = stat.removeprefix("minecraft.")
    item = item.removeprefix("minecraft.").removeprefix("minecraft:")
    return STAT_ALIASES.get(stat, stat), item


def stat_increments(ticks: Sequence[dict]) -> list[dict[tuple[str, str], int]]:
    """Per tick, the (stat, item) counters that rose since the previous stats (see module doc)."""
    out: list[dict[tuple[str, str], int]] = []
    last: dict[str, float] | None = None  # None until the baseline tick
    for tick in ticks:
        stats = tick.get("stats") or {}
        inc: dict[tuple[str, str], int] = {}
        values = {k: v for k, v in stats.items()
                  if isinstance(v, (int, float)) and not isinstance(v, bool)}
        if values and last is None:
            last = values  # baseline: counts from earlier in the session
        elif values:
            for key, value in values.items():
                delta = value - last.get(key, 0)
                if delta > 0:
                    item = parse_stat(key)
                    inc[item] = inc.get(item, 0) + int(math.ceil(delta))
                last[key] = value
        out.append(inc)
    return out


@dataclass(frozen=True)
class TaskRule:
    """Task `task` fires when counter `stat` of an item matching one of `items` (fnmatch) rises."""

    task: str
    stat: str
    items: tuple[str, ...]

    def matches(self, stat: str, item: str) -> bool:
        return stat == self.stat and any(fnmatch.fnmatchcase(item, p) for p in self.items)


TASK_RULES: tuple[TaskRule, ...] = (
    TaskRule("mine_log", "mine_block", ("*_log",)),  # any wood species (Nether stems are not logs)
    TaskRule("mine_cobblestone", "mine_block", ("stone", "cobblestone")),  # stone drops cobblestone
    TaskRule("mine_iron_ore", "mine_block", ("iron_ore", "deepslate_iron_ore")),
    TaskRule("mine_coal", "mine_block", ("coal_ore", "deepslate_coal_ore")),
    TaskRule("mine_diamond", "mine_block", ("diamond_ore", "deepslate_diamond_ore")),
    TaskRule("craft_planks", "craft_item", ("*_planks",)),
    TaskRule("craft_stick", "craft_item", ("stick",)),
    TaskRule("craft_crafting_table", "craft_item", ("crafting_table",)),
    TaskRule("craft_furnace", "craft_item", ("furnace",)),
    TaskRule("craft_iron_ingot", "craft_item", ("iron_ingot",)),  # smelting output counts as crafted
    TaskRule("craft_wooden_pickaxe", "craft_item", ("wooden_pickaxe",)),
    TaskRule("craft_stone_pickaxe", "craft_item", ("stone_pickaxe",)),
    TaskRule("craft_iron_pickaxe", "craft_item", ("iron_pickaxe",)),
    TaskRule("open_crafting_table", "custom", ("interact_with_crafting_table",)),
    TaskRule("open_furnace", "custom", ("interact_with_furnace",)),
    TaskRule("place_crafting_table", "use_item", ("crafting_table",)),  # using a block item = placing it
    TaskRule("place_furnace", "use_item", ("furnace",)),
    TaskRule("use_wooden_pickaxe", "use_item", ("wooden_pickaxe",)),  # a tool's use = a block mined with it
    TaskRule("use_stone_pickaxe", "use_item", ("stone_pickaxe",)),
    TaskRule("use_iron_pickaxe", "use_item", ("iron_pickaxe",)),
)
VPT_TASKS: tuple[str, ...] = tuple(r.task for r in TASK_RULES)
assert VPT_TASKS == PAPER_TASKS, "TASK_RULES must follow tab:mc_tasks (envs.tasks.PAPER_TASKS)"

# Milestone items (tab:mc_items) counted from the jsonl `inventory` ({type, quantity} per slot).
MILESTONE_ITEMS: dict[str, tuple[str, ...]] = {
    "log": ("*_log",), "planks": ("*_planks",), "stick": ("stick",),
    "crafting_table": ("crafting_table",), "wooden_pickaxe": ("wooden_pickaxe",),
    "cobblestone": ("cobblestone",), "stone_pickaxe": ("stone_pickaxe",), "iron_ore": ("iron_ore",),
    "furnace": ("furnace",), "iron_ingot": ("iron_ingot",), "iron_pickaxe": ("iron_pickaxe",),
    "diamond": ("diamond",),
}
assert tuple(MILESTONE_ITEMS) == MILESTONE_NAMES


def tick_task_events(increments: Sequence[dict[tuple[str, str], int]]) -> np.ndarray:
    """Per-tick increments → (T, 20) bool: task k fired at tick t."""
    out = np.zeros((len(increments), len(TASK_RULES)), bool)
    for t, inc in enumerate(increments):
        for stat, item in inc:
            for k, rule in enumerate(TASK_RULES):
                if rule.matches(stat, item):
                    out[t, k] = True
    return out


def inventory_counts(ticks: Sequence[dict]) -> np.ndarray:
    """(T, 12) int32 milestone-item counts; a tick without `inventory` keeps the previous counts."""
    out = np.zeros((len(ticks), len(MILESTONE_ITEMS)), np.int32)
    current = np.zeros(len(MILESTONE_ITEMS), np.int32)
    for t, tick in enumerate(ticks):
        inv = tick.get("inventory")
        if isinstance(inv, list):
            current = np.zeros(len(MILESTONE_ITEMS), np.int32)
            for slot in inv:
                if not isinstance(slot, dict):
                    continue
                name = str(slot.get("type", "")).removeprefix("minecraft:").removeprefix("minecraft.")
                qty = slot.get("quantity", 1)
                for j, patterns in enumerate(MILESTONE_ITEMS.values()):
                    if any(fnmatch.fnmatchcase(name, p) for p in patterns):
                        current[j] += int(qty) if isinstance(qty, (int, float)) else 1
        out[t] = current
    return out


# --------------------------------------------------------------------------- domains

# Item names that only the Nether or the End provide (or that are made from such items). Inclusive
# on purpose: a false positive moves an Overworld video to the Nether split, which the paper accepts;
# a miss would leak Nether visuals into the Overworld split, which it rules out.
NETHER_END_ITEMS: tuple[str, ...] = (
    "*nether*",  # netherrack, nether_bricks, nether_wart, nether_quartz_ore, netherite_*, ...
    "crimson_*", "warped_*", "soul_*", "*basalt", "*blackstone*", "*quartz*", "glowstone*",
    "shroomlight", "magma_block", "magma_cream", "ancient_debris", "blaze_*", "ghast_tear",
    "crying_obsidian", "respawn_anchor", "lodestone", "twisting_vines*", "weeping_vines*",
    "end_*", "purpur_*", "chorus_*", "popped_chorus_fruit", "shulker_shell", "*shulker_box",
    "elytra", "dragon_*",
)
ITEM_STATS = ("mine_block", "craft_item", "use_item", "pickup", "drop", "break_item")


def nether_items(increments: Sequence[dict[tuple[str, str], int]]) -> list[str]:
    """Nether/End items with an item event in the recording, first occurrence order."""
    seen: dict[str, None] = {}
    for inc in increments:
        for stat, item in inc:
            if stat in ITEM_STATS and any(fnmatch.fnmatchcase(item, p) for p in NETHER_END_ITEMS):
                seen.setdefault(item)
    return list(seen)


def recording_domain(increments: Sequence[dict[tuple[str, str], int]]) -> str:
    return "nether" if nether_items(increments) else "overworld"


# --------------------------------------------------------------------------- recordings and splits

_CHUNK_SUFFIX = re.compile(r"[._-]chunk[._-]?\d+$", re.IGNORECASE)
_VERSION_DIR = re.compile(r"^(\d+)\.(\d+)$")  # VPT's data/<major>.<minor>/ folders, e.g. 6.13
_SUBSET_DIR = re.compile(r"(?:^|[_-])(\d+)xx(?:$|[_-])", re.IGNORECASE)  # e.g. all_8xx_Jun_29


def chunk_id(recording_id: str) -> str:
    """The 5-minute chunk a recording belongs to: its id, minus a re-cut suffix (`.chunk_001`)."""
    return _CHUNK_SUFFIX.sub("", recording_id)


def chunk_unit(chunk: str) -> float:
    """A uniform number in [0, 1) from the chunk id's sha256 (deterministic, platform-independent)."""
    return int.from_bytes(hashlib.sha256(chunk.encode()).digest()[:8], "big") / 2.0**64


def split_of(recording_id: str, holdout_frac: float) -> Literal["train", "holdout"]:
    return "holdout" if chunk_unit(chunk_id(recording_id)) < holdout_frac else "train"


def recording_seed(recording_id: str) -> int:
    """The episode `seed` of a recording: 60 bits of its id's sha256 (fits int64)."""
    return int(hashlib.sha256(recording_id.encode()).hexdigest()[:15], 16)


def subset_of(parts: Sequence[str]) -> tuple[int | None, str | None]:
    """(subset, version) from a recording's folder names, nearest first: `6.13` → (6, '6.13'),
    `all_8xx_Jun_29` → (8, None); (None, None) if no folder names a subset."""
    for part in reversed(parts):
        m = _VERSION_DIR.match(part)
        if m:
            return int(m.group(1)), part
        m = _SUBSET_DIR.search(part)
        if m:
            return int(m.group(1)), None
    return None, None


@dataclass(frozen=True)
class Recording:
    id: str  # file stem, e.g. 'cheeky-cornflower-setter-02e496ce4abb-20220421-092639'
    video: Path
    actions: Path
    subset: int | None = None
    version: str | None = None

    @property
    def chunk(self) -> str:
        return chunk_id(self.id)

    @property
    def seed(self) -> int:
        return recording_seed(self.id)


@dataclass
class Discovery:
    recordings: list[Recording]  # sorted by id
    unpaired: list[tuple[str, str]] = field(default_factory=list)  # (id, message)
    duplicates: list[tuple[str, str]] = field(default_factory=list)  # (id, message)


def find_recordings(src: str | Path) -> Discovery:
    """Every `<id>.mp4` + `<id>.jsonl` pair under `src` (any depth, same folder)."""
    src = Path(src)
    if not src.is_dir():
        raise RecordingError(f"VPT folder {str(src)!r} does not exist or is not a folder", "missing")
    stems: dict[Path, dict[str, Path]] = {}
    for path in sorted(src.rglob("*")):
        if path.suffix.lower() in (".mp4", ".jsonl") and path.is_file() and not path.name.startswith("."):
            stems.setdefault(path.with_suffix(""), {})[path.suffix.lower()] = path
    found = Discovery([])
    first: dict[str, Recording] = {}
    for stem, files in sorted(stems.items(), key=lambda kv: (kv[0].name, str(kv[0]))):
        rid = stem.name
        if set(files) != {".mp4", ".jsonl"}:
            have, lack = next(iter(files.values())), ".jsonl" if ".mp4" in files else ".mp4"
            found.unpaired.append((rid, f"{str(have)!r} has no matching {lack} file"))
            continue
        subset, version = subset_of(stem.parent.relative_to(src).parts)
        rec = Recording(rid, files[".mp4"], files[".jsonl"], subset, version)
        if rid in first:
            found.duplicates.append((rid, f"{str(rec.video)!r} repeats the id of {str(first[rid].video)!r}; "
                                          f"only the first is imported"))
            continue
        first[rid] = rec
        found.recordings.append(rec)
    return found


# --------------------------------------------------------------------------- frames

# Frame layout, video reading and the cursor glyph: `dreamer4.data.vpt_frames`.


def check_alignment(rec: Recording, frames: int, ticks: int) -> str:
    """'extra_frame' (frames = ticks + 1, every tick's effect is filmed) or 'last_tick_unfilmed'
    (frames = ticks); anything else raises `MismatchError`."""
    if frames == ticks + 1:
        return "extra_frame"
    if frames == ticks:
        return "last_tick_unfilmed"
    raise MismatchError(
        f"recording {rec.id!r}: video {str(rec.video)!r} decodes {frames} frames but "
        f"{str(rec.actions)!r} has {ticks} ticks (expected {ticks} or {ticks + 1} frames)")


# --------------------------------------------------------------------------- one recording → rows


@dataclass
class RecordingRows:
    """Everything of an episode but its pixels, row-aligned (N rows = video frames)."""

    keys: np.ndarray  # (N, 23) bool: the action that led to frame r (row 0: none)
    mouse: np.ndarray  # (N,) int64 mouse class (row 0: NULL_MOUSE)
    camera: np.ndarray  # (N, 2) float32 degrees (pitch, yaw) before quantisation
    null: np.ndarray  # (N,) bool
    gui: np.ndarray  # (N,) bool GUI open at frame r
    cursor: list[tuple[float, float] | None]  # per frame: cursor to draw, or None
    events: np.ndarray  # (N, 20) bool task events on entering frame r
    inventory: np.ndarray  # (N, 12) int32 milestone items at frame r
    domain: str
    nether_items: list[str]
    unmapped_keys: tuple[str, ...]


def recording_rows(ticks: Sequence[dict], frames: int, *, version: str | None = None,
                   fix_stuck_attack: bool = True, draw_cursor: bool = True) -> RecordingRows:
    """Align ticks to `frames` episode rows (frames ∈ {T, T+1}, see `check_alignment`)."""
    t_count = len(ticks)
    assert frames in (t_count, t_count + 1), f"{frames} frames for {t_count} ticks"
    acts = encode_ticks(ticks, version=version, fix_stuck_attack=fix_stuck_attack)
    inc = stat_increments(ticks)
    tick_events = tick_task_events(inc)
    n = frames
    keys = np.zeros((n, len(KEYS)), bool)
    keys[1:] = acts.keys[:n - 1]
    mouse = np.full(n, NULL_MOUSE, np.int64)
    mouse[1:] = acts.mouse[:n - 1]
    camera = np.zeros((n, 2), np.float32)
    camera[1:] = acts.camera[:n - 1]
    null = np.ones(n, bool)
    null[1:] = acts.null[:n - 1]
    snap = np.minimum(np.arange(n), t_count - 1)  # the tick whose snapshot belongs to frame r
    gui = np.array([bool(ticks[i].get("isGuiOpen")) for i in snap])
    cursor: list[tuple[float, float] | None] = [None] * n
    if draw_cursor:
        for r, i in enumerate(snap):
            m = ticks[i]["mouse"]
            if gui[r] and isinstance(m.get("x"), (int, float)) and isinstance(m.get("y"), (int, float)):
                cursor[r] = (float(m["x"]), float(m["y"]))
    events = np.zeros((n, len(TASK_RULES)), bool)
    upto = min(n, t_count)
    events[1:upto] = tick_events[1:upto]  # tick 0's increments are empty by construction
    return RecordingRows(keys=keys, mouse=mouse, camera=camera, null=null, gui=gui, cursor=cursor,
                         events=events, inventory=inventory_counts(ticks)[snap],
                         domain=recording_domain(inc), nether_items=nether_items(inc),
                         unmapped_keys=acts.unmapped_keys)
