"""Recording a play-through: a video of what the page showed plus the action log that reproduces it.

Files, named by the server (`<UTC time>-seed<S>`; the client never names a file):
- `<stem>.mp4` (OpenCV `mp4v`), or `<stem>.gif` (imageio / Pillow) where OpenCV cannot write mp4:
  the model frame and the real game side by side (black once the real game is over), each scaled
  ×4 with nearest neighbour, at the server's target FPS.
- `<stem>.jsonl`: line 1 a header (format, model identity, noise seed, prefix, compile choice, threads,
  torch version, device, video file and the first video frame's step); then one event per line, from the
  start of the stream the recording began in (so it replays from a start context even when the
  recording began mid-stream): `{"event": "reset", "seed", "domain", "k"}`, `{"event": "k", "k"}`,
  `{"event": "step", "t", "action", "hash"}`. `dreamer4 play --replay LOG` re-generates every step
  and prints its hash beside the logged one.
The log is written as events happen (flushed per line), so a crash keeps what was played.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch

from dreamer4.play.session import Frame, PlayError

LOG_FORMAT = 1
LOG_KIND = "dreamer4-play-log"
SCALE = 4
GIF_MAX_FRAMES = 3000  # a GIF is kept in memory until it is written


def _mp4_writer(path: Path, fps: float, size: tuple[int, int]):
    try:
        import cv2
    except ImportError:
        return None
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
    if not writer.isOpened():
        return None
    return writer


class Recorder:
    """Writes one recording (module docstring). Frames and events come from the generator thread."""

    def __init__(self, out_dir: str | Path, header: dict, events: list[dict], fps: float, seed: int,
                 video: str = "mp4"):
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        stem = f"{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}-seed{seed}"
        n = 0
        while any((self.dir / f"{stem}{'' if n == 0 else f'-{n}'}{ext}").exists() for ext in (".jsonl", ".mp4", ".gif")):
            n += 1
        self.stem = stem if n == 0 else f"{stem}-{n}"
        self.fps = fps
        self.want = video
        self.video_path: Path | None = None
        self._writer = None
        self._gif: list[np.ndarray] = []
        self.frames = 0
        self.log_path = self.dir / f"{self.stem}.jsonl"
        self._log = open(self.log_path, "w")
        self._header = dict(header)
        self._pending = list(events)  # written after the header, once the video kind is known

    def _open_video(self, size: tuple[int, int]) -> None:
        writer = _mp4_writer(self.dir / f"{self.stem}.mp4", self.fps, size) if self.want == "mp4" else None
        if writer is not None:
            self._writer, self.video_path = writer, self.dir / f"{self.stem}.mp4"
        else:
            self.video_path = self.dir / f"{self.stem}.gif"
        self._write({"format": LOG_FORMAT, "kind": LOG_KIND, **self._header, "video": self.video_path.name})
        for ev in self._pending:
            self._write(ev)
        self._pending = []

    def _write(self, obj: dict) -> None:
        self._log.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self._log.flush()

    def event(self, ev: dict) -> None:
        if self._pending or self.video_path is None:
            self._pending.append(ev)
        else:
            self._write(ev)

    def frame(self, frame: Frame) -> None:
        real = frame.real if frame.real is not None else np.zeros_like(frame.model)
        image = np.concatenate([frame.model, real], axis=1).repeat(SCALE, 0).repeat(SCALE, 1)
        if self.video_path is None:
            self._header["video_from"] = {"start": frame.start, "t": frame.t}
            self._open_video((image.shape[1], image.shape[0]))
        if self._writer is not None:
            self._writer.write(np.ascontiguousarray(image[..., ::-1]))  # OpenCV wants BGR
        elif len(self._gif) < GIF_MAX_FRAMES:
            self._gif.append(image)
        self.frames += 1

    def close(self) -> dict:
        """Finish both files; returns {"video": name or None, "log": name, "frames": n}."""
        if self.video_path is None:  # no frame arrived: header and events only
            self._write({"format": LOG_FORMAT, "kind": LOG_KIND, **self._header, "video": None})
            for ev in self._pending:
                self._write(ev)
            self._pending = []
        self._log.close()
        if self._writer is not None:
            self._writer.release()
        elif self._gif:
            import imageio.v3 as iio

            iio.imwrite(self.video_path, np.stack(self._gif), duration=1000 / self.fps, loop=0)
        return {"video": self.video_path.name if self.frames else None, "log": self.log_path.name,
                "frames": self.frames}


def log_header(session, threads: int | None = None) -> dict:
    """What a log records besides its events (module docstring)."""
    from dreamer4.play.session import model_identity

    return {"model": model_identity(session.model), "noise_seed": session.noise_seed, "prefix": session.prefix,
            "compile": session.compile,
            "threads": torch.get_num_threads() if threads is None else threads, "torch": torch.__version__,
            "device": str(next(session.model.dynamics.parameters()).device),
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def read_log(path: str | Path) -> tuple[dict, list[dict]]:
    """(header, events) of a play log; `PlayError` naming the file and line on anything else."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise PlayError(f"cannot read play log {str(path)!r} ({e.strerror or e})") from None
    rows = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise PlayError(f"play log {str(path)!r} line {i}: not JSON ({e.msg})") from None
        if not isinstance(row, dict):
            raise PlayError(f"play log {str(path)!r} line {i}: expected a JSON object")
        rows.append(row)
    if not rows or rows[0].get("kind") != LOG_KIND or rows[0].get("format") != LOG_FORMAT:
        raise PlayError(f"{str(path)!r} is not a play log (format {LOG_FORMAT}): its first line must be the "
                        f"header written by `dreamer4 play` recording")
    events = rows[1:]
    if not events or events[0].get("event") != "reset":
        raise PlayError(f"play log {str(path)!r} must begin (after the header) with a reset event")
    return rows[0], events
