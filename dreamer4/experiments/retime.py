"""`dreamer4 cascade retime`: the FPS of every current (row, seed) of a cascade-like spec timed again from
the row's kept checkpoint, all pairs in one process, one after another (docs/cascade.md "Re-timing FPS").

`cascade run` times each pair's FPS right after training it, in whatever moment that is: with `--jobs 2`
beside another process's training, so one row's FPS over its seeds spreads by ±30–80% and the speed claims
stay open. Re-timing reloads each pair's dynamics checkpoint (runs/<profile>/<experiment>/<row>-<hash>/)
and the shared tokenizer, and runs the same `measure.measure_fps` under the same protocol on whatever the
machine is now — meant to be an otherwise idle one — in rounds: every pair once per round, the order
reversed every other round (the machine's speed drifts over minutes: two single-pass re-timings of
cascade_long, one after the other, differed by up to ×1.6 on the rows timed last), the pair's FPS the median
over rounds. Each pair gets `<row>/seed<S>.fps.json` beside its
result (the measured record is never edited); `results.load_results` reads the FPS from there when the
config hash matches, and the table says so. Training, FVD and train-step timings are untouched.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Callable, Iterable

from dreamer4.experiments.cascade import DEFAULT_STAGES, MeasureError
from dreamer4.experiments.resolve import resolve, select
from dreamer4.experiments.results import fps_path, read_result, seed_path, staleness
from dreamer4.experiments.spec import load_spec
from dreamer4.io import atomic_write_json
from dreamer4.records import run_record


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def retime(profile: str, spec_path: str | Path, rows: Iterable[str] | None = None, *,
           results_root: str | Path = "results", seeds: Iterable[int] | None = None,
           overrides: Iterable[str] = (), work_dir: str | Path | None = None, rounds: int = 3,
           log: Callable[[str], None] = _stderr) -> list[Path]:
    """Re-time the FPS of every selected current (row, seed) in `rounds` rounds over all of them; the
    `.fps.json` files written, in order.
    `work_dir`: the one `cascade run` was given (default: runs/<profile>/<experiment>, shared stages in
    runs/<profile>/shared)."""
    import torch

    from dreamer4.experiments.measure import _machine, _set_threads, load_dynamics, measure_fps, protocol
    from dreamer4.train.loop import resolve_device

    if rounds < 1:
        raise MeasureError(f"rounds={rounds}: re-timing needs at least one round")
    spec = load_spec(spec_path)
    chosen = select(resolve(spec, profile, overrides), rows)
    label = f"{spec.experiment}/{profile}"
    pairs = []
    for row in chosen:
        for seed in (tuple(seeds) if seeds else spec.seeds_at(profile)):
            seeded = row.at_seed(seed)
            path = seed_path(results_root, spec, profile, row.id, seed)
            why = staleness(read_result(path), seeded, spec)
            if why is not None:
                log(f"[{label}] row {row.id} seed {seed}: not re-timed ({why})")
                continue
            root = Path(work_dir) if work_dir is not None else seeded.config.path(seeded.config.runs_dir) / spec.experiment
            ckpt = root / f"{row.id}-{seeded.config_hash}" / "dynamics" / "checkpoints" / "last.pt"
            if not ckpt.is_file():
                raise MeasureError(f"no checkpoint for row {row.id!r} seed {seed} at {ckpt} (re-timing needs the "
                                   f"run folders `cascade run` left); re-run `dreamer4 cascade run --spec "
                                   f"{spec_path} --profile {profile} --rows {row.id}` after deleting its result")
            pairs.append((seeded, seed, path, ckpt.parent.parent))
    if not pairs:
        raise MeasureError(f"{label}: no current result to re-time; run `dreamer4 cascade run --spec {spec_path} "
                           f"--profile {profile}` first")
    # The shared tokenizer, found as `cascade run` found it: the first row's config at the spec's first seed.
    first = chosen[0].at_seed(spec.seeds_at(profile)[0])
    shared_dir = Path(work_dir) / "shared" if work_dir is not None else first.config.path(first.config.runs_dir) / "shared"
    shared: dict = {"progress": lambda *a, **k: None}
    for stage in DEFAULT_STAGES:
        if stage.name in ("dataset", "tokenizer"):
            shared[stage.name] = stage.run(first.config, shared, shared_dir)
    tokenizer = shared["tokenizer"].tokenizer.to(resolve_device(first.config.train.device))
    models = []
    for row, seed, path, run_dir in pairs:
        _set_threads(row.config)
        device = resolve_device(row.config.train.device)
        # outside inference mode: the streaming path reads parameter versions
        models.append((load_dynamics(row.config, run_dir, device), device))
    points = [[(p.value, p.config) for p in row.sweep] if row.sweep else [(None, row.config)] for row, *_ in pairs]
    timed: list[list[list[dict]]] = [[[] for _ in pts] for pts in points]  # pair → point → one per round
    t0 = time.perf_counter()
    for r in range(rounds):
        # Every pair once per round, the order reversed every other round, so that a drift of the
        # machine's speed over the minutes a round takes does not line up with the rows' order.
        order = range(len(pairs)) if r % 2 == 0 else reversed(range(len(pairs)))
        for k in order:
            (model, _), (row, _, _, _) = models[k], pairs[k]
            _set_threads(row.config)
            with torch.inference_mode():
                for j, (_, pcfg) in enumerate(points[k]):
                    timed[k][j].append(measure_fps(model, tokenizer, pcfg, protocol(pcfg)))
        log(f"[{label}] round {r + 1}/{rounds}: {len(pairs)} pairs ({time.perf_counter() - t0:.0f}s)")
    written = []
    for k, (row, seed, path, _) in enumerate(pairs):
        per_point = [_over_rounds(runs) for runs in timed[k]]
        metrics = ({"sweep": [{"value": v, **m} for (v, _), m in zip(points[k], per_point)]} if row.sweep
                   else per_point[0])
        record = run_record(row.config)
        record.update(kind="fps re-timing", row=row.id, seed=seed, rounds=rounds, metrics=metrics,
                      machine=_machine(models[k][1]), wall_s=time.perf_counter() - t0)
        written.append(atomic_write_json(fps_path(path), record))
        fps = metrics.get("fps", [p["fps"] for p in metrics.get("sweep", [])])
        log(f"[{label}] row {row.id} seed {seed}: fps {fps} → {written[-1]}")
    return written


def _over_rounds(runs: list[dict]) -> dict:
    """One pair's FPS over the rounds: the median of the rounds' medians, their spread, every repeat."""
    import statistics

    fps = [m["fps"] for m in runs]
    detail = dict(runs[0]["fps_detail"], rounds=fps, repeats=[x for m in runs for x in m["fps_detail"]["repeats"]])
    return {"fps": statistics.median(fps), "fps_spread": statistics.stdev(fps) if len(fps) > 1 else 0.0,
            "fps_detail": detail}
