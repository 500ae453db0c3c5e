"""VPT recordings' frames: the token layout of a frame (paper appendix A), video decoding with
OpenCV (frame count, size and corruption checks) and the cursor VPT draws while a GUI is open.
The recordings, actions, ticks and tasks are `dreamer4.data.vpt`; the importer `dreamer4.data.vpt_import`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dreamer4.data.vpt import GUI_REFERENCE_HEIGHT, RecordingError

@dataclass(frozen=True)
class FrameLayout:
    """How a frame becomes tokens (paper appendix A): zero pad below/right, patchify, bottleneck
    N_b × D_b reshaped to N_z × (N_b·D_b / N_z) for the dynamics."""

    height: int
    width: int
    pad: tuple[int, int]  # (rows below, cols right)
    patch: int
    num_latents: int  # N_b
    bottleneck_dim: int  # D_b
    spatial_tokens: int  # N_z

    def __post_init__(self):
        h, w = self.padded
        if h % self.patch or w % self.patch:
            raise ValueError(f"patch {self.patch} must divide the padded frame {h}×{w}")
        if (self.num_latents * self.bottleneck_dim) % self.spatial_tokens:
            raise ValueError(f"N_b·D_b = {self.num_latents * self.bottleneck_dim} is not divisible "
                             f"by N_z = {self.spatial_tokens}")

    @property
    def padded(self) -> tuple[int, int]:
        return self.height + self.pad[0], self.width + self.pad[1]

    @property
    def grid(self) -> tuple[int, int]:
        return self.padded[0] // self.patch, self.padded[1] // self.patch

    @property
    def patch_tokens(self) -> int:
        return self.grid[0] * self.grid[1]

    @property
    def patch_dim(self) -> int:
        return self.patch * self.patch * 3

    @property
    def channels(self) -> int:
        """Values per dynamics spatial token."""
        return self.num_latents * self.bottleneck_dim // self.spatial_tokens


# The paper's: 360×640 padded to 384×640 (not the minimal 368, which would give 23×40 = 920 tokens),
# 16×16 patches → 24×40 = 960 tokens; 512×16 bottleneck → 256 spatial tokens × 32 channels.
PAPER_LAYOUT = FrameLayout(height=360, width=640, pad=(24, 0), patch=16, num_latents=512,
                           bottleneck_dim=16, spatial_tokens=256)


def layout_of(cfg: Any) -> FrameLayout:
    """The layout a resolved `Config` builds (its tokenizer and dynamics sections)."""
    tok = cfg.tokenizer
    return FrameLayout(height=tok.image_height or tok.image_size, width=tok.image_size,
                       pad=tuple(tok.pad), patch=tok.patch, num_latents=tok.num_latents,
                       bottleneck_dim=tok.bottleneck_dim, spatial_tokens=cfg.dynamics.spatial_tokens)


def pad_frames(frames: np.ndarray, pad: tuple[int, int]) -> np.ndarray:
    """(..., H, W, 3) → (..., H + pad[0], W + pad[1], 3), zeros below and right."""
    widths = [(0, 0)] * (frames.ndim - 3) + [(0, pad[0]), (0, pad[1]), (0, 0)]
    return np.pad(frames, widths)


def patchify(frames: np.ndarray, patch: int) -> np.ndarray:
    """(..., H, W, 3) → (..., (H/p)·(W/p), p·p·3), patches in row-major grid order."""
    *lead, h, w, c = frames.shape
    assert h % patch == 0 and w % patch == 0, f"patch {patch} must divide {h}×{w}"
    x = frames.reshape(*lead, h // patch, patch, w // patch, patch, c)
    x = np.moveaxis(x, -4, -3)  # (..., H/p, W/p, p, p, c)
    return x.reshape(*lead, (h // patch) * (w // patch), patch * patch * c)


# Our own 16×16 arrow cursor ('#' outline, 'o' fill), drawn top-left at the mouse position.
_CURSOR_ART = (
    "#...............", "##..............", "#o#.............", "#oo#............",
    "#ooo#...........", "#oooo#..........", "#ooooo#.........", "#oooooo#........",
    "#ooooooo#.......", "#oooo#####......", "#oo#oo#.........", "#o#.#oo#........",
    "##..#oo#........", "#....#oo#.......", ".....#oo#.......", "......##........",
)
_CURSOR = np.array([[{"#": 1, "o": 2}.get(ch, 0) for ch in row] for row in _CURSOR_ART], np.uint8)


def draw_cursor(frame: np.ndarray, x: float, y: float) -> None:
    """Draw the cursor in place (RGB uint8 frame) with its tip at pixel (x, y); clipped at edges."""
    h, w = frame.shape[:2]
    x0, y0 = int(x), int(y)
    ch, cw = min(_CURSOR.shape[0], h - y0), min(_CURSOR.shape[1], w - x0)
    if ch <= 0 or cw <= 0 or x0 < 0 or y0 < 0:
        return
    glyph = _CURSOR[:ch, :cw]
    region = frame[y0:y0 + ch, x0:x0 + cw]
    region[glyph == 1] = (16, 16, 16)
    region[glyph == 2] = (255, 255, 255)


@dataclass(frozen=True)
class VideoInfo:
    frames: int  # decoded, frame-accurate
    declared: int  # the container's frame count (an estimate; -1 if unknown)
    height: int
    width: int
    fps: float


def _open(path: Path) -> cv2.VideoCapture:
    if not path.is_file():
        raise RecordingError(f"video {str(path)!r} does not exist", "corrupt_video")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise RecordingError(f"video {str(path)!r} cannot be opened by OpenCV (not a video, or "
                             f"corrupt/truncated: e.g. an mp4 cut before its index)", "corrupt_video")
    return cap


def probe_video(path: str | Path) -> VideoInfo:
    """Count the frames by decoding every one (container counts can be wrong)."""
    path = Path(path)
    cap = _open(path)
    try:
        declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or -1)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        h, w = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        n = 0
        while cap.grab():
            n += 1
    finally:
        cap.release()
    if n == 0:
        raise RecordingError(f"video {str(path)!r} decodes no frames (corrupt?)", "corrupt_video")
    return VideoInfo(n, declared, h, w, fps)


def iter_frames(path: str | Path, count: int, size: tuple[int, int],
                cursors: Sequence[tuple[float, float] | None] | None = None) -> Iterator[np.ndarray]:
    """Yield exactly `count` RGB uint8 frames of `size` (h, w), resized with INTER_AREA when the
    video's size differs; `cursors[i]` (x, y in the 720-high GUI space) draws the cursor on frame i
    at native resolution first. Raises `RecordingError` if the video yields fewer frames."""
    path = Path(path)
    cap = _open(path)
    shape = None
    try:
        for i in range(count):
            ok, frame = cap.read()
            if not ok:
                raise RecordingError(f"video {str(path)!r} ended after {i} of {count} frames on the "
                                     f"second read (unstable decode)", "corrupt_video")
            if shape is None:
                shape = frame.shape
            elif frame.shape != shape:
                raise RecordingError(f"video {str(path)!r} changes frame size at frame {i}: "
                                     f"{frame.shape[:2]} after {shape[:2]}", "corrupt_video")
            frame = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)  # OpenCV decodes BGR
            if cursors is not None and cursors[i] is not None:
                scale = frame.shape[0] / GUI_REFERENCE_HEIGHT
                draw_cursor(frame, cursors[i][0] * scale, cursors[i][1] * scale)
            if frame.shape[:2] != tuple(size):
                frame = cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA)
            yield frame
    finally:
        cap.release()
