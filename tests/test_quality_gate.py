"""The quality gate (`dreamer4.experiments.quality`, judged in `dreamer4.experiments.regress`) at the smoke
profile, on the committed smoke bundle `checkpoints/smoke/` and frames `benchmarks/baselines/quality-frames.npz`:

- the committed stored values of every profile are current for the committed bundle, frames and protocol
  (a new golden model without `make regress-baseline` fails here, by name);
- the real gate (I3D) passes on unmodified code, bit-identical on the machine class that stored the values,
  and `dreamer4 regress check` exits 1 with a planted off-by-one RoPE position in the KV-cache path;
- planted regressions — that RoPE off-by-one, a skipped context frame, a wrong τ for context frames — each
  fail the gate; a 2× slower sampler fails the FPS gate. These are judged against values the unmodified
  code measures in this module, with a cheap stand-in feature extractor for FVD/KVD (I3D costs ~3 s a clip
  on this CPU), so they take seconds;
- the judge itself: direction words, tolerances, the cross-machine-class path.
"""

import copy
import inspect
import shutil
import time

import numpy as np
import pytest
import torch

from dreamer4.cli import main
from dreamer4.experiments import fps as F
from dreamer4.experiments import quality as Q
from dreamer4.experiments import regress as R
from dreamer4.metrics.i3d import I3D_EXTRACTOR_ID
from dreamer4.world_model import load_world_model
from fakes import PooledFeatures

PROFILE = "smoke"
PROT = Q.PROTOCOLS[PROFILE]


# --------------------------------------------------------------------------- planted regressions


def _rope_off_by_one(mp):
    """After the context prefill the stream's time position is one too far, so every generated frame's
    RoPE offset to its context is off by one (a bug in the cache's position bookkeeping). Planted on
    the sampler's cache object (`.pos`, the next frame's absolute time index), whichever cache the
    sampler streams on."""
    from dreamer4.sampling import InteractiveSampler

    reset = InteractiveSampler.reset

    def planted(self, *args, **kwargs):
        reset(self, *args, **kwargs)
        if self.frames:  # a context was prefilled
            self.cache.pos += 1

    mp.setattr(InteractiveSampler, "reset", planted)


def _skip_context_frame(mp):
    """The newest context frame (and its action) never reaches the cache."""
    from dreamer4.sampling import InteractiveSampler

    reset, sig = InteractiveSampler.reset, inspect.signature(InteractiveSampler.reset)

    def planted(self, *args, **kwargs):
        bound = sig.bind(self, *args, **kwargs)
        a = bound.arguments
        if a.get("context") is not None and a["context"].shape[1] > 1:
            for k in ("context", "context_action", "context_mask"):
                if a.get(k) is not None:
                    a[k] = a[k][:, :-1]
        return reset(*bound.args, **bound.kwargs)

    mp.setattr(InteractiveSampler, "reset", planted)


def _wrong_context_tau(mp):
    """Context frames corrupted to τ = 1 − τ_ctx: the paper's "τ_ctx = 0.1" read literally (90% noise)."""
    from dreamer4.sampling import InteractiveSampler

    init = InteractiveSampler.__init__

    def planted(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.context_signal = 1.0 - self.context_signal  # still on the K_max grid

    mp.setattr(InteractiveSampler, "__init__", planted)


def _slow_sampler(mp):
    """Every sampler step takes ten times as long (same frames): far beyond the gate's −25% and
    beyond the ×2 swings of wall time on a loaded machine, so the test does not hinge on the load."""
    from dreamer4.sampling import InteractiveSampler

    step = InteractiveSampler.step

    def planted(self, *args, **kwargs):
        t0 = time.perf_counter()
        out = step(self, *args, **kwargs)
        time.sleep(9 * (time.perf_counter() - t0))
        return out

    mp.setattr(InteractiveSampler, "step", planted)


QUALITY_PLANTS = {"rope_off_by_one": _rope_off_by_one, "skipped_context_frame": _skip_context_frame,
                  "wrong_context_tau": _wrong_context_tau}


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def reference():
    """The unmodified code's values with the stand-in extractor, stored as the gate stores them."""
    wm = load_world_model("golden", PROFILE)
    frames = Q.select(Q.load_frames(), PROT)
    ex = PooledFeatures()
    ev = Q.evaluate(wm, frames, PROT, ex)
    noise = Q.measure_noise(wm, frames, PROT, ex, ev["values"], log=lambda s: None)
    stored = {"key": {}, "classes": {F.machine_class(): Q.class_entry(ev["values"], noise, ev["eval_s"])}}
    return {"wm": wm, "frames": frames, "ex": ex, "values": ev["values"], "noise": noise, "stored": stored}


def _judge(ref, cls=None):
    ev = Q.evaluate(ref["wm"], ref["frames"], PROT, ref["ex"])
    return R.judge_quality(PROFILE, ev["values"], ref["stored"], cls)


# --------------------------------------------------------------------------- stored values are current


@pytest.mark.parametrize("profile", sorted(Q.PROTOCOLS))
def test_stored_quality_values_are_current(profile):
    stored = Q.read_stored(Q.stored_path(profile))
    frames = Q.select(Q.load_frames(), Q.PROTOCOLS[profile])
    key = Q.gate_key(profile, Q.bundle_dir(profile), frames, f"{I3D_EXTRACTOR_ID}:fp32")
    stale = Q.stale_fields(stored["key"], key)
    assert not stale, f"stored quality values are stale ({'; '.join(stale)}): run `{Q.refresh_command(profile)}`"
    assert stored["classes"], "no machine class stored"
    for cls, entry in stored["classes"].items():
        assert set(entry["noise"]) == set(Q.FLOORS) and entry["values"]["n"] == Q.PROTOCOLS[profile].windows


def test_a_replaced_bundle_makes_the_gate_refuse_stale_values(tmp_path, monkeypatch, capsys):
    bundle = tmp_path / "smoke"
    shutil.copytree(Q.bundle_dir(PROFILE), bundle)
    card = bundle / "dynamics.json"
    card.write_text(card.read_text().replace('"sha256": "', '"sha256": "0', 1))  # another model's card
    monkeypatch.setattr(Q, "bundle_dir", lambda profile: bundle)
    gate = R.quality_gate(PROFILE)
    assert gate.status == "missing" and gate.code == 2
    assert "stored quality values are stale (bundle.dynamics_sha256" in gate.message
    assert "run `make regress-baseline PROFILE=smoke`" in gate.message
    with pytest.raises(SystemExit) as e:
        main(["regress", "quality", "--profile", PROFILE])
    assert e.value.code == 2 and "stale" in capsys.readouterr().err


def test_missing_inputs_name_the_command(tmp_path, monkeypatch):
    assert "no stored quality values" in R.quality_gate(PROFILE, stored_path=tmp_path / "none.json").message
    gate = R.quality_gate(PROFILE, frames_path=tmp_path / "none.npz")
    assert gate.status == "missing" and "dreamer4 regress make-frames" in gate.message
    monkeypatch.setattr(Q, "bundle_dir", lambda profile: tmp_path / "no_bundle")
    gate = R.quality_gate(PROFILE)
    assert gate.status == "missing" and "make smoke-model" in gate.message
    assert R.quality_gate("paper").status == "missing"


def test_damaged_frames_file_is_one_line(tmp_path):
    path = tmp_path / "frames.npz"
    path.write_bytes(Q.FRAMES_PATH.read_bytes()[:5000])
    with pytest.raises(Q.QualityInputError, match="truncated or not an .npz"):
        Q.load_frames(path)
    np.savez(path, image=np.zeros((2, 3), np.uint8))
    with pytest.raises(Q.QualityInputError, match="lacks"):
        Q.load_frames(path)


# --------------------------------------------------------------------------- the real gate (I3D)


def test_smoke_gate_passes_and_a_planted_regression_makes_check_exit_1(monkeypatch, tmp_path, capsys):
    stored = Q.read_stored(Q.stored_path(PROFILE))
    own = stored["classes"].get(F.machine_class(), {}).get("torch") == torch.__version__
    # `check` = quality then FPS; the FPS gate is held at its baseline here (timings are tested below and
    # in tests/test_regress.py), so the exit code is the quality gate's
    m = F.measure_fps(PROFILE, prot=F.FPSProtocol(frames=1, repeats=1, ref_runs=1))
    baseline = tmp_path / "fps.json"
    monkeypatch.setattr(R, "measure_fps", lambda profile, threads, overrides: m)
    R.write_fps_baseline(PROFILE, baseline, log=lambda s: None)
    capsys.readouterr()
    assert main(["regress", "check", "--profile", PROFILE, "--baseline", str(baseline)]) == 0
    out = capsys.readouterr().out
    assert "quality gate [smoke]: pass" in out and "fps gate [smoke]: pass" in out, out
    # exact hashes where the values were stored, a float tolerance elsewhere
    assert ("generated frames bit-identical" if own else "has no stored values") in out, out
    _rope_off_by_one(monkeypatch)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["regress", "check", "--profile", PROFILE, "--baseline", str(baseline)])
    err = capsys.readouterr().err
    assert e.value.code == 1 and "beyond float noise" in err and "make regress-baseline PROFILE=smoke" in err


# --------------------------------------------------------------------------- planted regressions


def test_unmodified_code_passes_bit_identical(reference):
    gate = _judge(reference)
    assert gate.status == "pass" and "bit-identical" in gate.message, gate.message


@pytest.mark.parametrize("plant", sorted(QUALITY_PLANTS))
def test_a_planted_regression_fails_the_gate(plant, reference, monkeypatch):
    QUALITY_PLANTS[plant](monkeypatch)
    gate = _judge(reference)
    assert gate.status == "fail" and gate.code == 1, gate.message
    assert "beyond float noise" in gate.message and "NOT bit-identical" in gate.message
    # also where the values came from another machine class (the tolerance alone must catch it)
    assert _judge(reference, cls="x86_64-other-cpu").status == "fail"


def test_a_planted_slow_sampler_fails_the_fps_gate(monkeypatch):
    prot = F.FPSProtocol(frames=8, repeats=3, ref_runs=3)
    base = F.measure_fps(PROFILE, prot=prot)
    _slow_sampler(monkeypatch)
    slow = F.measure_fps(PROFILE, prot=prot)
    gate = R.judge_fps(slow, base)
    assert gate.status == "fail" and "REGRESSION" in gate.message, gate.message
    assert slow["fps_normalized"] < 0.75 * base["fps_normalized"]


# --------------------------------------------------------------------------- the judge


def test_other_machine_class_is_compared_within_the_tolerance(reference):
    gate = R.judge_quality(PROFILE, reference["values"], reference["stored"], cls="x86_64-other-cpu")
    assert gate.status == "pass" and "has no stored values: compared with those of" in gate.message


def test_judge_tolerance_and_direction(reference):
    stored, values = reference["stored"], reference["values"]
    entry = stored["classes"][F.machine_class()]
    tol = Q.tolerance(entry["noise"])
    assert all(tol[k] >= Q.FLOORS[k] and tol[k] >= Q.NOISE_FACTOR * reference["noise"][k] for k in tol)

    def moved(**delta):
        v = copy.deepcopy(values)
        for k, d in delta.items():
            v[k] += d
        return R.judge_quality(PROFILE, v, stored)

    assert moved(fvd=0.5 * tol["fvd"]).status == "pass"  # within float noise
    worse = moved(fvd=2 * tol["fvd"] + 1.0)
    assert worse.status == "fail" and "REGRESSION" in worse.message and "fvd Δ" in worse.message
    better = moved(psnr=2 * tol["psnr"] + 0.1)
    assert better.status == "fail" and "CHANGED" in better.message and "(better)" in better.message
    v = copy.deepcopy(values)
    v["psnr_by_window_step"][0][3] += 10 * tol["psnr_by_window_step"]  # one window-step moved
    gate = R.judge_quality(PROFILE, v, stored)
    assert gate.status == "fail" and "psnr_by_window_step" in gate.message
