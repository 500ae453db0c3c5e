"""Self-describing run folders: `config.yaml`, `metrics.jsonl`, `results.json`, tqdm progress.

A run folder holds

- `config.yaml` — the fully resolved config (written once at start; a resumed run checks that
  its config hash matches, so one folder never mixes two configurations);
- `metrics.jsonl` — one JSON object per line, each with `step`, `kind` (`train`/`eval`) and
  wall time `time_s` (training wall time since the run began, summed over resumes);
- `checkpoints/last.pt` — the latest resumable checkpoint (`dreamer4.train.checkpoint`);
- `results.json` — `run_record(cfg)` plus the final metrics, written atomically at the end.

Resuming after a crash: lines logged after the checkpoint being resumed from are dropped
(`MetricsLog.truncate_after`), so the file always reads as one uninterrupted curve.

Under torchrun only rank 0 writes (config, metrics, results, progress); the other ranks get a
`NullLog` and a silent bar (`dreamer4.train.distributed`).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

from dreamer4.errors import ConfigError
from dreamer4.io import atomic_write_json, atomic_write_text
from dreamer4.train.distributed import is_main


class RunConfigError(ConfigError, RuntimeError):
    """A run folder holds a run of another config: resuming it would mix two configurations. A
    ConfigError (the CLI prints it as one line) and a RuntimeError (what this raised before)."""


def _clean(value: Any) -> Any:
    """JSON-friendly scalar: tensors → float, NaN/inf → None (JSON has no NaN)."""
    if hasattr(value, "item") and getattr(value, "numel", lambda: 1)() == 1:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class MetricsLog:
    """Append-only JSONL metrics file (`metrics.jsonl`), line-buffered so a crash loses ≤ 1 line."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", buffering=1)

    def write(self, step: int, kind: str, **values: Any) -> dict:
        record = {"step": int(step), "kind": kind, **{k: _clean(v) for k, v in values.items()}}
        self._file.write(json.dumps(record) + "\n")
        return record

    def truncate_after(self, step: int) -> None:
        """Drop records with `step > step` (logged after the checkpoint we resume from)."""
        self._file.close()
        kept = [r for r in read_metrics(self.path) if r["step"] <= step]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in kept))
        self._file = open(self.path, "a", buffering=1)

    def close(self) -> None:
        self._file.close()


class NullLog(MetricsLog):
    """What ranks other than 0 log to: records are built (and returned) but not written."""

    def __init__(self):
        self.path = None

    def write(self, step: int, kind: str, **values: Any) -> dict:
        return {"step": int(step), "kind": kind, **{k: _clean(v) for k, v in values.items()}}

    def truncate_after(self, step: int) -> None:
        pass

    def close(self) -> None:
        pass


def read_metrics(path: str | Path, kind: str | None = None) -> list[dict]:
    """All records of a `metrics.jsonl` (optionally of one kind); a torn last line is skipped."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a crash mid-line: the only line that can be torn
            continue
        if kind is None or record.get("kind") == kind:
            out.append(record)
    return out


class RunDir:
    """One run's folder. `open` writes/checks `config.yaml`; `finish` writes `results.json`.
    `agent`: an agent run, whose config hash covers every agent field (`config.config_hash`)."""

    def __init__(self, path: str | Path, agent: bool = False):
        self.path = Path(path)
        self.agent = agent
        self.ckpt_dir = self.path / "checkpoints"
        self.last_ckpt = self.ckpt_dir / "last.pt"
        self.metrics_path = self.path / "metrics.jsonl"
        self.results_path = self.path / "results.json"
        self.config_path = self.path / "config.yaml"

    def open(self, cfg: Any) -> MetricsLog:
        from dreamer4.config_load import dump_yaml
        from dreamer4.records import config_hash

        if is_main():
            self.path.mkdir(parents=True, exist_ok=True)
        text = f"# config_hash: {config_hash(cfg, agent=self.agent)}\n" + dump_yaml(cfg)
        if self.config_path.exists() and self.last_ckpt.exists():
            old = self.config_path.read_text().splitlines()[0]
            if old != text.splitlines()[0]:
                raise RunConfigError(
                    f"{self.path} holds a run with a different config ({old}); "
                    f"resume with the same config or choose another run folder")
        if not is_main():  # every rank checks the config above; only rank 0 writes
            return NullLog()
        atomic_write_text(self.config_path, text)
        return MetricsLog(self.metrics_path)

    def finish(self, record: dict) -> Path:
        if is_main():
            atomic_write_json(self.results_path, record)
        return self.results_path


class Progress:
    """A tqdm bar over steps that shows the latest metrics; silent when stderr is not a TTY
    unless `force` (CI logs then get one line per `log_every` instead of carriage returns)."""

    def __init__(self, total: int, initial: int = 0, desc: str = "train"):
        from tqdm import tqdm

        self.enabled = is_main()  # one bar per run, not per rank
        self.bar = tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True,
                        disable=not (self.enabled and sys.stderr.isatty()), leave=True)
        self._tty = sys.stderr.isatty()
        self.desc = desc

    def update(self, step: int, **values: Any) -> None:
        if not self.enabled:
            return
        self.bar.n = step
        text = {k: f"{v:.4g}" if isinstance(v, float) else str(v) for k, v in values.items()}
        if self._tty:
            self.bar.set_postfix(text, refresh=True)
        else:
            print(f"[{self.desc}] step {step}/{self.bar.total} " +
                  " ".join(f"{k}={v}" for k, v in text.items()), file=sys.stderr, flush=True)

    def close(self) -> None:
        self.bar.close()
