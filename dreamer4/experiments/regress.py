"""Regression gates (`make regress`, `dreamer4 regress ...`): fail when the shipped model's generations
change beyond float noise, or interactive FPS falls beyond a stated tolerance (docs/cascade.md
"Regression gates").

- **quality** — the bundle `checkpoints/<profile>/` generates continuations of the committed holdout
  windows with fixed seeds in fp32 (`dreamer4.experiments.quality`); PSNR / SSIM (mean and per window
  and step), FVD and KVD against `benchmarks/baselines/quality-<profile>.json`. It runs the code, so it
  sees regressions in the tokenizer, the sampler, the KV cache and the metrics. Gate: fail when any value
  moves by more than its tolerance (`NOISE_FACTOR` × the float noise measured at refresh, per machine
  class) — in either direction: on a fixed model with fixed seeds a change is a change of the code's
  behaviour; a wanted one is shown with `dreamer4 compare` and then stored with `make regress-baseline`.
  On the machine class that stored the values the frames are also compared bit for bit (reported).
- **fps** — the profile's model generating at batch 1, K = 4, KV cache, each frame decoded, as frames per
  unit of a fixed plain-torch reference workload timed interleaved with it (`dreamer4.experiments.fps`).
  Baseline: `benchmarks/baselines/<profile>-fps-<machine class>.json` (`write_fps_baseline`): the ratio is
  not portable between CPU kinds, so a machine class without a baseline is refused, naming the command
  that makes one. Gate: fail when normalized FPS < (1 − FPS_TOLERANCE) × baseline.

Inputs made for other inputs (the bundle's weights, the frames, the protocol, the profile model's config,
K, threads, the reference workload) are refused as stale rather than compared. Exit codes: 0 pass,
1 regression, 2 missing or stale inputs (the message names the command that makes them). `check` runs
both gates: 1 if either regressed, else 2 if either lacks inputs, else 0.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from dreamer4.config import REPO_ROOT
from dreamer4.experiments import quality as Q
from dreamer4.experiments.fps import FPS_PROTOCOLS, machine_class, measure_fps
from dreamer4.io import atomic_write_json

# Normalized FPS may fall at most 25% below its baseline: on this shared 2-core machine it moved between
# 0.456 and 0.546 from one load regime to another (baselines taken 20 minutes apart: 0.537 and 0.462), a
# −16% swing that −15% would report as a regression; a 2× slow-down (−50%) stays far outside.
FPS_TOLERANCE = 0.25
BASELINE_FORMAT = 2  # 2: one file per machine class, written by `write_fps_baseline`
BASELINES = REPO_ROOT / "benchmarks" / "baselines"
EXIT = {"pass": 0, "fail": 1, "missing": 2}


def fps_baseline_path(profile: str, cls: str | None = None) -> Path:
    return BASELINES / f"{profile}-fps-{cls or machine_class()}.json"


def fps_baseline_command(profile: str) -> str:
    return f"make regress-baseline PROFILE={profile}"


@dataclass(frozen=True)
class Gate:
    """One gate's verdict: `status` pass | fail (a regression) | missing (inputs absent or stale)."""

    name: str
    status: str
    message: str

    @property
    def code(self) -> int:
        return EXIT[self.status]


def exit_code(gates: Iterable[Gate]) -> int:
    """1 if any gate regressed, else 2 if any lacks inputs, else 0."""
    codes = {g.code for g in gates}
    return 1 if 1 in codes else 2 if 2 in codes else 0


def _pct(x: float) -> str:
    return f"{100 * x:+.1f}%"


def _rel(path: Path) -> str:
    path = Path(path)
    return str(path.relative_to(REPO_ROOT)) if path.is_relative_to(REPO_ROOT) else str(path)


# --------------------------------------------------------------------------- fps gate

BASELINE_KEYS = ("profile", "steps", "decode", "threads", "device", "reference", "model_hash", "machine_class")


class BaselineError(ValueError):
    """A baseline file that is missing, unreadable or made for other inputs."""


BASELINE_MEASUREMENTS = 3  # a baseline is the median of this many measurements (one spreads ±7 % at load 3–5)


def write_fps_baseline(profile: str, path: str | Path | None = None, threads: int = 1,
                       overrides: Iterable[str] = (), log: Callable[[str], None] = print) -> dict:
    """Measure normalized FPS on this machine `BASELINE_MEASUREMENTS` times and write the median one as
    its class's baseline; return the file's content."""
    from dreamer4.records import provenance

    runs = sorted((measure_fps(profile, threads, overrides) for _ in range(BASELINE_MEASUREMENTS)),
                  key=lambda m: m["fps_normalized"])
    m = runs[len(runs) // 2]
    path = Path(path) if path is not None else fps_baseline_path(profile, m["machine_class"])
    data = {"baseline_format": BASELINE_FORMAT, "gate": "fps", "measurement": m,
            "fps_normalized_measurements": [r["fps_normalized"] for r in runs],
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "refresh": fps_baseline_command(profile),
            "provenance": provenance()}
    atomic_write_json(path, data)
    log(f"fps baseline [{profile}] {m['machine_class']}: normalized FPS {m['fps_normalized']:.3f} "
        f"(raw {m['fps']:.2f} FPS) → {_rel(path)}")
    return data


def read_fps_baseline(path: str | Path) -> dict:
    """The measurement of a baseline file (`write_fps_baseline`), plus its `created` and provenance."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise BaselineError(f"no FPS baseline at {_rel(path)}") from None
    except (OSError, ValueError) as e:
        raise BaselineError(f"FPS baseline {_rel(path)} is unreadable ({e})") from None
    m = data.get("measurement") if isinstance(data, dict) else None
    if data.get("baseline_format") != BASELINE_FORMAT or not isinstance(m, dict) \
            or not isinstance(m.get("fps_normalized"), (int, float)):
        raise BaselineError(f"FPS baseline {_rel(path)} is not of baseline format {BASELINE_FORMAT} "
                            f"(written by {fps_baseline_command('<profile>')})")
    return {**m, "created": data.get("created"), "provenance": data.get("provenance", {})}


def judge_fps(measured: dict, baseline: dict, tolerance: float = FPS_TOLERANCE) -> Gate:
    """Compare a `measure_fps` result with a baseline (`read_fps_baseline`)."""
    profile = measured["profile"]
    where = f"fps gate [{profile}]"
    differ = [f"{k} {baseline.get(k)!r} → {measured.get(k)!r}" for k in BASELINE_KEYS
              if baseline.get(k) != measured.get(k)]
    if differ:
        return Gate("fps", "missing", f"{where}: the baseline was made for other inputs ({'; '.join(differ)}); "
                                      f"refresh it: {fps_baseline_command(profile)}")
    cur, base = measured["fps_normalized"], baseline["fps_normalized"]
    change = cur / base - 1
    ok = cur >= (1 - tolerance) * base
    detail = (f"normalized FPS {cur:.3f} frames/reference unit vs baseline {base:.3f} ({_pct(change)}, "
              f"tolerance -{100 * tolerance:.0f}%); raw FPS {measured['fps']:.2f} (baseline {baseline['fps']:.2f}), "
              f"reference unit {1e3 * measured['reference_s']:.2f} ms "
              f"(baseline {1e3 * baseline['reference_s']:.2f} ms); "
              f"K={measured['steps']}, decode, {measured['threads']} thread(s), {measured['machine_class']}")
    if not ok:
        return Gate("fps", "fail", f"{where}: REGRESSION — {detail}")
    note = "" if change <= tolerance else f" (faster than the baseline by more than {100 * tolerance:.0f}%: " \
                                          f"consider refreshing it with {fps_baseline_command(profile)})"
    return Gate("fps", "pass", f"{where}: pass — {detail}{note}")


def fps_gate(profile: str, baseline_path: str | Path | None = None, threads: int = 1, overrides: Iterable[str] = (),
             log: Callable[[str], None] = print) -> Gate:
    where = f"fps gate [{profile}]"
    if profile not in FPS_PROTOCOLS:
        return Gate("fps", "missing", f"{where}: not measurable at this profile (the gate runs at "
                                      f"{', '.join(FPS_PROTOCOLS)})")
    cls = machine_class()
    path = Path(baseline_path) if baseline_path is not None else fps_baseline_path(profile, cls)
    if baseline_path is None and not path.is_file():
        known = sorted(p.name[len(f"{profile}-fps-"):-5] for p in BASELINES.glob(f"{profile}-fps-*.json"))
        return Gate("fps", "missing", f"{where}: no FPS baseline for this machine class {cls} "
                                      f"(baselines exist for: {', '.join(known) or 'none'}); normalized FPS is not "
                                      f"comparable across CPU kinds — make one here: {fps_baseline_command(profile)}")
    try:
        baseline = read_fps_baseline(path)
    except BaselineError as e:
        return Gate("fps", "missing", f"{where}: {e}; make it with: {fps_baseline_command(profile)}")
    log(f"{where}: measuring (baseline {_rel(path)}, {baseline.get('created')})")
    return judge_fps(measure_fps(profile, threads, overrides), baseline)


# --------------------------------------------------------------------------- quality gate


def _fmt(k: str, x: float) -> str:
    return f"{x:.4f}" if k == "ssim" else f"{x:.3f}"


def judge_quality(profile: str, values: dict, stored: dict, cls: str | None = None) -> Gate:
    """Compare evaluated `values` (`quality.evaluate`) with stored values (`quality.read_stored`, key
    already checked) of machine class `cls` — or, where it has none, of the class that stored them."""
    import torch

    where = f"quality gate [{profile}]"
    cls = cls or machine_class()
    classes = stored["classes"]
    if not classes:
        return Gate("quality", "missing", f"{where}: the stored values hold no machine class; make them: "
                                          f"{Q.refresh_command(profile)}")
    own = cls in classes
    ref_cls = cls if own else sorted(classes)[0]
    entry = classes[ref_cls]
    ref, tol = entry["values"], Q.tolerance(entry["noise"])  # the current rule on the stored noise
    d = Q.differences(values, ref)
    over = [k for k in Q.FLOORS if not d[k] <= tol[k]]
    worse = [k for k in over if k in Q.METRICS and
             ((values[k] > ref[k]) if k in Q.LOWER_IS_BETTER else (values[k] < ref[k]))]
    identical = values["frames_sha256"] == ref["frames_sha256"]
    n_same = sum(a == b for a, b in zip(values["window_sha256"], ref["window_sha256"]))
    summary = ", ".join(f"{k.upper()} {_fmt(k, values[k])} (stored {_fmt(k, ref[k])})" for k in Q.METRICS)
    summary += f" at N={values['n']} windows"
    if own and entry.get("torch") == torch.__version__:
        bits = ("generated frames bit-identical to the stored ones" if identical else
                f"generated frames NOT bit-identical ({n_same}/{len(ref['window_sha256'])} windows equal) on the "
                f"machine class that stored them")
    else:
        bits = (f"machine class {cls} (torch {torch.__version__}) has no stored values: compared with those of "
                f"{ref_cls} (torch {entry.get('torch')}) within their float-noise tolerance; frames "
                f"{'bit-identical' if identical else 'not bit-identical'}")
    if over:
        changes = "; ".join(f"{k} Δ {d[k]:.3g} > tolerance {tol[k]:.3g}"
                            + (f" ({'worse' if k in worse else 'better'})" if k in Q.METRICS else "") for k in over)
        # worse beyond noise is a regression; any other move is still an unexplained change of behaviour
        label = "REGRESSION" if worse else "CHANGED"
        return Gate("quality", "fail", f"{where}: {label} — outputs moved beyond float noise: {changes}. {summary}; "
                                       f"{bits}. If the change is intended, compare the models (dreamer4 compare) "
                                       f"and store the new values: {Q.refresh_command(profile)}")
    return Gate("quality", "pass", f"{where}: pass — {summary}; every value within its float-noise tolerance; {bits}")


def quality_gate(profile: str, stored_path: str | Path | None = None, frames_path: str | Path = Q.FRAMES_PATH,
                 extractor=None, log: Callable[[str], None] = print) -> Gate:
    from dreamer4.metrics.i3d import I3D_EXTRACTOR_ID
    from dreamer4.world_model import WorldModelError, load_world_model

    where = f"quality gate [{profile}]"
    if profile not in Q.PROTOCOLS:
        return Gate("quality", "missing", f"{where}: no quality gate at this profile (it runs at "
                                          f"{', '.join(Q.PROTOCOLS)})")
    prot = Q.PROTOCOLS[profile]
    bundle = Q.bundle_dir(profile)
    make = "make smoke-model" if profile == "smoke" else f"make golden-model PROFILE={profile}"
    try:
        frames = Q.select(Q.load_frames(frames_path), prot)
        eid = extractor.extractor_id if extractor is not None else f"{I3D_EXTRACTOR_ID}:fp32"
        key = Q.gate_key(profile, bundle, frames, eid)
    except WorldModelError as e:
        return Gate("quality", "missing", f"{where}: {e}; make it: {make}")
    except Q.QualityInputError as e:
        return Gate("quality", "missing", f"{where}: {e}")
    path = Path(stored_path) if stored_path is not None else Q.stored_path(profile)
    try:
        stored = Q.read_stored(path)
    except Q.QualityInputError as e:
        return Gate("quality", "missing", f"{where}: {e}; make them: {Q.refresh_command(profile)}")
    stale = Q.stale_fields(stored["key"], key)
    if stale:
        return Gate("quality", "missing", f"{where}: stored quality values are stale ({'; '.join(stale)}): "
                                          f"run `{Q.refresh_command(profile)}`")
    try:
        wm = load_world_model(bundle, profile)
    except WorldModelError as e:
        return Gate("quality", "missing", f"{where}: {e}; make it: {make}")
    log(f"{where}: generating {prot.windows} × {prot.horizon} frames with {wm.name}, then I3D on "
        f"{2 * prot.windows} clips (stored values {_rel(path)})")
    ev = Q.evaluate(wm, frames, prot, extractor if extractor is not None else Q.make_extractor(prot))
    gate = judge_quality(profile, ev["values"], stored)
    return Gate(gate.name, gate.status, f"{gate.message} [{ev['eval_s']:.0f} s]")


# --------------------------------------------------------------------------- CLI


def _fps(args) -> Gate:
    return fps_gate(args.profile, args.baseline, args.threads, args.overrides)


def _quality(args) -> Gate:
    return quality_gate(args.profile)


def _run(*gates: Callable[[], Gate]) -> None:
    """Run the gates in order, printing each verdict as it comes; exit with `exit_code`."""
    done = []
    for gate in gates:
        done.append(gate())
        print(done[-1].message, file=sys.stdout if done[-1].status == "pass" else sys.stderr, flush=True)
    code = exit_code(done)
    if code:
        raise SystemExit(code)


def _cmd_check(args):
    _run(lambda: _quality(args), lambda: _fps(args))


def _cmd_fps(args):
    _run(lambda: _fps(args))


def _cmd_quality(args):
    _run(lambda: _quality(args))


def _cmd_baseline(args):
    if args.only in (None, "quality"):
        if args.profile in Q.PROTOCOLS:
            Q.refresh(args.profile)
        else:
            print(f"quality [{args.profile}]: no quality gate at this profile; skipped", file=sys.stderr)
    if args.only in (None, "fps"):
        write_fps_baseline(args.profile, threads=args.threads, overrides=args.overrides)


def _cmd_make_smoke_model(args):
    Q.make_smoke_model(args.out)


def _cmd_make_frames(args):
    path = Q.make_frames(args.data, args.out)
    print(f"gate frames → {_rel(path)} (the stored quality values of every profile are now stale: "
          f"{Q.refresh_command('<profile>')})")


def add_parser(sub) -> None:
    """Register `regress check|quality|fps|baseline|make-smoke-model|make-frames` (for `dreamer4.cli`)."""
    from dreamer4.config import PROFILES

    grp = sub.add_parser("regress", help="regression gates: generation quality and FPS against committed values "
                                         "(exit 1 on a regression, 2 on missing inputs)"
                         ).add_subparsers(dest="sub", required=True)
    for name, func, text in (
            ("check", _cmd_check, "both gates (make regress)"),
            ("quality", _cmd_quality, "the shipped bundle's generations vs benchmarks/baselines/quality-<profile>.json "
                                      "(fails on any change beyond float noise)"),
            ("fps", _cmd_fps, f"normalized interactive FPS vs benchmarks/baselines/<profile>-fps-<machine class>.json "
                              f"(fails below -{100 * FPS_TOLERANCE:.0f}%%)"),
            ("baseline", _cmd_baseline, "measure and store both gates' values on this machine (make regress-baseline)")):
        p = grp.add_parser(name, help=text)
        p.add_argument("--profile", default="small", choices=PROFILES)
        p.add_argument("overrides", nargs="*", metavar="key=value",
                       help="dotted overrides of the profile config (FPS model only)")
        if name in ("check", "fps", "baseline"):
            p.add_argument("--threads", type=int, default=1, help="torch threads of the FPS gate (default: %(default)s)")
        if name in ("check", "fps"):
            p.add_argument("--baseline", default=None,
                           help="FPS baseline (default: benchmarks/baselines/<profile>-fps-<machine class>.json)")
        if name == "baseline":
            p.add_argument("--only", choices=("quality", "fps"), default=None, help="refresh one gate only")
        p.set_defaults(func=func)
    p = grp.add_parser("make-smoke-model", help="train checkpoints/smoke/ from nothing (~2 min; then "
                                                "`dreamer4 regress baseline --profile smoke --only quality`)")
    p.add_argument("--out", default=None, help="bundle folder (default: checkpoints/smoke)")
    p.set_defaults(func=_cmd_make_smoke_model)
    p = grp.add_parser("make-frames", help="rebuild benchmarks/baselines/quality-frames.npz from a dataset's holdout")
    p.add_argument("--data", default="data/small", help="dataset folder (default: %(default)s)")
    p.add_argument("--out", default=str(Q.FRAMES_PATH), help="frames file (default: %(default)s)")
    p.set_defaults(func=_cmd_make_frames)
