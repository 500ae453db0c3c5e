"""The quality gate's measurement: a committed world-model bundle generates, with fixed seeds and in fp32,
continuations of fixed holdout windows; PSNR / SSIM per window and step, FVD and KVD, and hashes of the
generated frames are compared with stored values (`dreamer4 regress quality`, judged in
`dreamer4.experiments.regress`; docs/cascade.md "Regression gates").

Inputs, all committed, so a fresh clone needs neither data nor training:
- **Frames**: `benchmarks/baselines/quality-frames.npz`, `FRAME_WINDOWS` windows of `FRAME_CONTEXT` +
  `HORIZON` recorded frames with their actions, evenly spread over the holdout episodes of `data/small`
  (`make_frames`; the models never trained on them). A file rather than frames regenerated from the
  Crafter env at gate time: the gate then measures the model code, not the env or the contractor, and
  costs no env steps; its content hash keys the stored values.
- **Model**: the bundle `checkpoints/<profile>/` (`dreamer4.world_model`): at `small` the golden model
  (recipes/golden.yaml, docs/dynamics.md "The golden model"), at `smoke` a tiny model `make_smoke_model`
  trains in about two minutes (`make smoke-model`).
- **Stored values**: `benchmarks/baselines/quality-<profile>.json`, keyed by the bundle's weight sha256s,
  the frames' hash, the protocol and the I3D extractor id (a mismatch is "stale", never compared), and
  per `fps.machine_class()`: the values, the generated frames' sha256 and the float-noise tolerance.

Protocol (`PROTOCOLS`): per window, the last `context` recorded frames are encoded by the bundle's
tokenizer, the dynamics generates `HORIZON` = 16 frames from them with the recorded actions (KV cache,
the bundle's K and τ_ctx, batch `batch`, batch k's noise seeded `seed + k`: `windows.generate_pixels`,
the code path of `eval dynamics` and actgen), each decoded by the streaming tokenizer decoder. PSNR /
SSIM against the recorded frames; FVD / KVD between the N generated and the N recorded 16-frame clips
(one clip per window, I3D fp32). One torch thread, fp32, no autocast: same code + bundle + machine
class ⇒ bit-identical frames.

Tolerance. Across CPU kinds (AVX2 vs AVX-512/AMX kernels round differently) and after float-reordering
refactors, outputs move by float noise. `refresh` measures that noise: it reruns the evaluation
`perturbations` times with every float weight of the bundle and of the I3D multiplied by
(1 + ε·u), u ~ U(−1, 1), ε = `PERTURB_EPS` (a few ulp, the size of a kernel's rounding differences),
and stores per value max |Δ|. The gate allows `NOISE_FACTOR` × that noise (at least `FLOORS`). The
proxy is measured on one machine class; a machine class without stored values is compared with it
(docs/cascade.md says what was and was not measured).

Dimension letters: N windows, T = context + horizon frames, H = horizon.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable

import numpy as np

from dreamer4.config import REPO_ROOT
from dreamer4.data.episodes import DatasetError
from dreamer4.io import atomic_write_bytes, atomic_write_json

if TYPE_CHECKING:
    from dreamer4.world_model import WorldModel

BASELINES = REPO_ROOT / "benchmarks" / "baselines"
FRAMES_PATH = BASELINES / "quality-frames.npz"
FRAMES_FORMAT = 1
QUALITY_FORMAT = 1  # bump when the evaluation or the stored layout changes (every stored file goes stale)
FRAME_WINDOWS, FRAME_CONTEXT, HORIZON = 32, 8, 16  # what the committed frames file holds
PERTURB_EPS = 2.0 ** -22  # relative weight perturbation of the noise estimate: 2 ulp of fp32
NOISE_FACTOR = 10.0  # allowed change = NOISE_FACTOR × the measured float noise (at least FLOORS)
# Floors, only for a value whose measured noise happens to be 0, a little above the noise measured at
# smoke (per window-step PSNR 1.1e-5 dB, SSIM 9e-6; FVD/KVD 1e-5 relative): a planted off-by-one RoPE
# position moves per-window-step PSNR by 6e-4 dB there, a skipped context frame by 5e-2 dB.
FLOORS = {"psnr": 1e-6, "ssim": 1e-6, "fvd": 1e-5, "kvd": 1e-6, "psnr_by_window_step": 2e-5,
          "ssim_by_window_step": 2e-5}
METRICS = ("psnr", "ssim", "fvd", "kvd")  # headline values; lower is better for fvd, kvd
LOWER_IS_BETTER = {"fvd", "kvd"}


class QualityInputError(DatasetError):
    """A gate input (frames file, stored values) that is missing, damaged or of another format."""


@dataclass(frozen=True)
class QualityProtocol:
    """Sizes of the quality gate at one profile (module docstring)."""

    windows: int  # N holdout windows (≤ FRAME_WINDOWS); FVD/KVD have N clips on each side
    context: int  # context frames given to the model (≤ FRAME_CONTEXT and ≤ C − 1)
    batch: int  # windows per generation batch (part of the protocol: kernels may round per batch size)
    seed: int = 0
    i3d_batch: int = 4
    perturbations: int = 2  # noise-estimate reruns at refresh
    horizon: int = HORIZON


PROTOCOLS = {
    "smoke": QualityProtocol(windows=2, context=2, batch=2, i3d_batch=2),  # 4 I3D clips: ~12 s
    # N = 16: 32 I3D clips, ~85 s on one loaded core (0.38 clips/s measured; 1.5 clips/s is two idle cores).
    "small": QualityProtocol(windows=16, context=8, batch=16),
}


def stored_path(profile: str) -> Path:
    return BASELINES / f"quality-{profile}.json"


def refresh_command(profile: str) -> str:
    return f"make regress-baseline PROFILE={profile}"


def _sha256(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class GateFrames:
    """The committed windows: image (N, T, h, w, 3) uint8, action (N, T) int64 (action[t] led to
    frame t), mask (N, T) bool (False at an episode's reset frame), ids "<episode>@<start>"."""

    image: np.ndarray
    action: np.ndarray
    mask: np.ndarray
    ids: list[str]
    context: int  # recorded context frames before the horizon
    meta: dict

    @property
    def sha256(self) -> str:
        return _sha256(self.image, self.action, self.mask)


def make_frames(data_dir: str | Path, out: str | Path = FRAMES_PATH, windows: int = FRAME_WINDOWS,
                context: int = FRAME_CONTEXT, horizon: int = HORIZON, domain: str = "overworld") -> Path:
    """Write the gate's frames file from a dataset's holdout episodes: `windows` windows of
    context + horizon frames evenly spread over every valid start (as `windows.holdout_windows`)."""
    from dreamer4.data.episodes import Dataset

    ds = Dataset.open(data_dir)
    T = context + horizon
    eps = [e for e in ds.select("holdout", [domain]) if e.frames >= T]
    if not eps:
        raise QualityInputError(f"dataset {str(data_dir)!r} has no {domain} holdout episode of {T} frames")
    cum = np.concatenate([[0], np.cumsum([e.frames - T + 1 for e in eps])])
    ranks = np.linspace(0, cum[-1] - 1, num=min(windows, int(cum[-1]))).round().astype(np.int64)
    which = np.searchsorted(cum, ranks, side="right") - 1
    out_arrays = {"image": [], "action": [], "mask": []}
    ids, loaded = [], (-1, None)
    for e_idx, s in zip(which.tolist(), (ranks - cum[which]).tolist()):
        if loaded[0] != e_idx:
            loaded = (e_idx, ds.read(eps[e_idx]))
        ep = loaded[1]
        out_arrays["image"].append(ep.image[s:s + T])
        out_arrays["action"].append(np.asarray(ep.action[s:s + T], np.int64))
        out_arrays["mask"].append(np.arange(s, s + T) != 0)
        ids.append(f"{eps[e_idx].file}@{s}")
    arrays = {k: np.stack(v) for k, v in out_arrays.items()}
    manifest = ds.manifest
    meta = {"format": FRAMES_FORMAT, "source": str(data_dir), "identity_hash": manifest.get("identity_hash"),
            "identity": manifest.get("identity"), "split": "holdout", "domain": domain, "context": context,
            "horizon": horizon, "episodes": {e.file: e.sha256 for e in eps}}
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays, ids=np.array(ids), meta=np.array(json.dumps(meta, sort_keys=True)))
    return atomic_write_bytes(out, buf.getvalue())


def load_frames(path: str | Path = FRAMES_PATH) -> GateFrames:
    """Read the frames file (no pickles); one-line `QualityInputError` naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise QualityInputError(f"no gate frames file {str(path)!r}; it is committed (git checkout it), or "
                                f"rebuild it from a dataset: dreamer4 regress make-frames --data data/small")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("image", "action", "mask", "ids", "meta")}
    except KeyError as e:
        raise QualityInputError(f"gate frames file {str(path)!r} lacks {e}; expected image, action, mask, ids, "
                                f"meta (make_frames)") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise QualityInputError(f"gate frames file {str(path)!r} is truncated or not an .npz archive "
                                f"({type(e).__name__})") from None
    meta = json.loads(str(arrays["meta"]))
    image, action, mask = arrays["image"], arrays["action"], arrays["mask"]
    if meta.get("format") != FRAMES_FORMAT or image.dtype != np.uint8 or image.ndim != 5 \
            or action.shape != image.shape[:2] or mask.shape != image.shape[:2]:
        raise QualityInputError(f"gate frames file {str(path)!r} is not of frames format {FRAMES_FORMAT} "
                                f"(image {image.shape} {image.dtype}, action {action.shape}, mask {mask.shape})")
    return GateFrames(image=image, action=action.astype(np.int64), mask=mask.astype(bool),
                      ids=[str(i) for i in arrays["ids"]], context=int(meta["context"]), meta=meta)


def select(frames: GateFrames, prot: QualityProtocol) -> GateFrames:
    """The protocol's windows: the first `windows`, their last `context` context frames + the horizon."""
    if prot.windows > len(frames.ids) or prot.context > frames.context or prot.horizon > frames.image.shape[1] - frames.context:
        raise QualityInputError(f"protocol {prot} needs more than the frames file holds ({len(frames.ids)} windows, "
                                f"{frames.context} context + {frames.image.shape[1] - frames.context} frames)")
    sl = (slice(0, prot.windows), slice(frames.context - prot.context, frames.context + prot.horizon))
    return GateFrames(image=frames.image[sl], action=frames.action[sl], mask=frames.mask[sl],
                      ids=frames.ids[:prot.windows], context=prot.context, meta=frames.meta)


# --------------------------------------------------------------------------- evaluation


@contextlib.contextmanager
def _one_thread():
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)  # results are bit-stable only at a fixed thread count
    try:
        yield
    finally:
        torch.set_num_threads(before)


_REFERENCE_FEATURES: dict[tuple, np.ndarray] = {}  # (frames sha, extractor id) → I3D features of the truth


def _features(extractor, clips: np.ndarray) -> np.ndarray:
    return np.asarray(extractor(clips), np.float64)


def reference_features(frames: GateFrames, extractor) -> np.ndarray:
    """I3D features (N, 400) of the recorded continuation clips; cached per process (they do not depend
    on the model; the gate recomputes them once per run, so an I3D regression is still seen)."""
    key = (frames.sha256, extractor.extractor_id, frames.context)
    if key not in _REFERENCE_FEATURES:
        _REFERENCE_FEATURES[key] = _features(extractor, frames.image[:, frames.context:])
    return _REFERENCE_FEATURES[key]


def generate(wm: WorldModel, frames: GateFrames, prot: QualityProtocol) -> np.ndarray:
    """uint8 (N, H, h, w, 3): the bundle's decoded continuations (module docstring)."""
    import torch

    from dreamer4.experiments.windows import Windows, batches, generate_pixels

    tok, model = wm.tokenizer, wm.dynamics
    device = next(model.parameters()).device
    C = frames.context
    if C > model.context - 1:
        raise QualityInputError(f"protocol context {C} exceeds the model's C − 1 = {model.context - 1}")
    with torch.inference_mode():  # the context latents: the tokenizer's own causal encoding of the window
        z = np.concatenate([tok.encode(torch.from_numpy(frames.image[sl, :C]).to(device)).float().cpu().numpy()
                            for sl in batches(len(frames.ids), prot.batch)])
    win = Windows(context=C, horizon=prot.horizon, domain=["overworld"] * len(frames.ids), ids=frames.ids,
                  z=z, image=frames.image, action=frames.action, mask=frames.mask)
    return generate_pixels(model, tok, wm.cfg, win, batch=prot.batch, seed=prot.seed)


def evaluate(wm: WorldModel, frames: GateFrames, prot: QualityProtocol, extractor) -> dict:
    """Generate and score (module docstring). Returns JSON-able `values` plus the arrays a paired
    comparison resamples: `pixels`, `gen_features`, `ref_features`, per-window-step `psnr_ws`/`ssim_ws`."""
    from dreamer4.metrics.fvd import FVDStats, fvd_from_stats, kvd
    from dreamer4.metrics.image import psnr, ssim

    t0 = time.perf_counter()
    with _one_thread():
        pixels = generate(wm, frames, prot)
        gen_s = time.perf_counter() - t0
        truth = frames.image[:, frames.context:]
        psnr_ws, ssim_ws = psnr(pixels, truth, cap_db=100.0), ssim(pixels, truth)  # (N, H)
        gen_f, ref_f = _features(extractor, pixels), reference_features(frames, extractor)
    eid = extractor.extractor_id
    fvd = fvd_from_stats(FVDStats.from_features(gen_f, eid), FVDStats.from_features(ref_f, eid)).fvd
    values = {"psnr": float(psnr_ws.mean()), "ssim": float(ssim_ws.mean()), "fvd": float(fvd),
              "kvd": float(kvd(gen_f, ref_f)), "psnr_by_step": psnr_ws.mean(0).tolist(),
              "ssim_by_step": ssim_ws.mean(0).tolist(), "psnr_by_window_step": psnr_ws.tolist(),
              "ssim_by_window_step": ssim_ws.tolist(), "n": len(frames.ids), "fvd_extractor": eid,
              "frames_sha256": _sha256(pixels), "window_sha256": [_sha256(p) for p in pixels]}
    return {"values": values, "pixels": pixels, "gen_features": gen_f, "ref_features": ref_f,
            "psnr_ws": psnr_ws, "ssim_ws": ssim_ws, "generate_s": gen_s, "eval_s": time.perf_counter() - t0}


def differences(values: dict, stored: dict) -> dict:
    """|Δ| per headline value and max |Δ| of the per-window-step arrays (the keys of `FLOORS`)."""
    out = {k: abs(values[k] - stored[k]) for k in METRICS}
    for k in ("psnr_by_window_step", "ssim_by_window_step"):
        a, b = np.asarray(values[k], np.float64), np.asarray(stored[k], np.float64)
        out[k] = float(np.abs(a - b).max()) if a.shape == b.shape else float("inf")
    return out


def tolerance(noise: dict) -> dict:
    return {k: max(NOISE_FACTOR * noise.get(k, 0.0), FLOORS[k]) for k in FLOORS}


@contextlib.contextmanager
def perturbed(modules: Iterable, eps: float, seed: int):
    """Multiply every float parameter and buffer of `modules` by (1 + eps·u), u ~ U(−1, 1) from `seed`;
    restore them on exit. Simulates the last-bit differences of other kernels (module docstring)."""
    import torch

    saved, g = [], torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in modules:
            for t in [*m.parameters(), *m.buffers()]:
                if t.is_floating_point():
                    saved.append((t, t.detach().clone()))
                    u = torch.rand(t.shape, generator=g, dtype=torch.float64) * 2 - 1
                    t.copy_((t.double() * (1 + eps * u)).to(t.dtype))
    try:
        yield
    finally:
        with torch.no_grad():
            for t, v in saved:
                t.copy_(v)


def measure_noise(wm: WorldModel, frames: GateFrames, prot: QualityProtocol, extractor, nominal: dict,
                  log: Callable[[str], None] = print) -> dict:
    """Max |Δ| of each gated value over `prot.perturbations` perturbed reruns (module docstring)."""
    noise = {k: 0.0 for k in FLOORS}
    for i in range(prot.perturbations):
        with perturbed([wm.tokenizer, wm.dynamics, extractor.model], PERTURB_EPS, seed=1000 + i):
            _REFERENCE_FEATURES.clear()  # the perturbed I3D must recompute the reference too
            ev = evaluate(wm, frames, prot, extractor)
        _REFERENCE_FEATURES.clear()
        d = differences(ev["values"], nominal)
        noise = {k: max(noise[k], d[k]) for k in noise}
        log(f"quality noise: perturbation {i + 1}/{prot.perturbations} (ε = {PERTURB_EPS:.2g}): " +
            ", ".join(f"{k} {v:.3g}" for k, v in d.items()))
    return noise


# --------------------------------------------------------------------------- stored values


def bundle_dir(profile: str) -> Path:
    from dreamer4.world_model import golden_dir

    return golden_dir(profile)


def gate_key(profile: str, bundle: Path, frames: GateFrames, extractor_id: str) -> dict:
    """What the stored values were made from; any difference makes them stale (module docstring)."""
    from dreamer4.world_model import read_card

    cards = {part: read_card(bundle, part) for part in ("tokenizer", "dynamics")}
    return {"quality_format": QUALITY_FORMAT, "profile": profile,
            "bundle": {f"{p}_sha256": c.get("sha256") for p, c in cards.items()},
            "frames_sha256": frames.sha256, "protocol": dataclasses.asdict(PROTOCOLS[profile]),
            "fvd_extractor": extractor_id}


def read_stored(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise QualityInputError(f"no stored quality values at {str(path)!r}")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise QualityInputError(f"stored quality values {str(path)!r} are unreadable ({e})") from None
    if not isinstance(data, dict) or data.get("key", {}).get("quality_format") != QUALITY_FORMAT \
            or not isinstance(data.get("classes"), dict):
        raise QualityInputError(f"stored quality values {str(path)!r} are not of quality format {QUALITY_FORMAT}")
    return data


def stale_fields(stored_key: dict, key: dict) -> list[str]:
    """'field old → new' for each part of the key that differs (nested one level)."""
    out = []
    for k in sorted(set(stored_key) | set(key)):
        a, b = stored_key.get(k), key.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{k}.{j} {str(a.get(j))[:12]} → {str(b.get(j))[:12]}" for j in sorted(set(a) | set(b))
                    if a.get(j) != b.get(j)]
        elif a != b:
            out.append(f"{k} {str(a)[:12]} → {str(b)[:12]}")
    return out


def class_entry(values: dict, noise: dict, eval_s: float) -> dict:
    import torch

    from dreamer4.experiments.fps import machine_class
    from dreamer4.records import provenance

    return {"machine_class": machine_class(), "torch": torch.__version__, "values": values, "noise": noise,
            "tolerance": tolerance(noise), "eval_s": eval_s, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "provenance": provenance()}


_EXTRACTORS: dict[int, object] = {}


def make_extractor(prot: QualityProtocol):
    """The gate's I3D (fp32, no compile, `prot.i3d_batch`: features depend on the batch size in the last
    bits), loaded once per process."""
    from dreamer4.metrics.fvd import I3DFeatures

    if prot.i3d_batch not in _EXTRACTORS:
        _EXTRACTORS[prot.i3d_batch] = I3DFeatures(batch_size=prot.i3d_batch, precision="fp32", compile=False)
    return _EXTRACTORS[prot.i3d_batch]


def refresh(profile: str, path: str | Path | None = None, frames_path: str | Path = FRAMES_PATH,
            log: Callable[[str], None] = print) -> dict:
    """Measure the stored values of this machine class (and its float noise) and write them: other
    classes' entries are kept when the key is unchanged, dropped when it changed (they are stale)."""
    from dreamer4.experiments.fps import machine_class
    from dreamer4.world_model import load_world_model

    prot = PROTOCOLS[profile]
    path = Path(path) if path is not None else stored_path(profile)
    bundle = bundle_dir(profile)
    wm = load_world_model(bundle, profile)
    frames = select(load_frames(frames_path), prot)
    extractor = make_extractor(prot)
    key = gate_key(profile, bundle, frames, extractor.extractor_id)
    t0 = time.perf_counter()
    ev = evaluate(wm, frames, prot, extractor)
    log(f"quality [{profile}]: PSNR {ev['values']['psnr']:.3f} dB, SSIM {ev['values']['ssim']:.4f}, "
        f"FVD {ev['values']['fvd']:.2f}, KVD {ev['values']['kvd']:.4f} (N={prot.windows}) in {ev['eval_s']:.0f} s")
    noise = measure_noise(wm, frames, prot, extractor, ev["values"], log)
    try:
        old = read_stored(path)
    except QualityInputError:
        old = {}
    classes = dict(old.get("classes", {})) if old.get("key") == key else {}
    classes[machine_class()] = class_entry(ev["values"], noise, ev["eval_s"])
    data = {"key": key, "bundle": str(bundle.relative_to(REPO_ROOT)) if bundle.is_relative_to(REPO_ROOT) else str(bundle),
            "model": wm.name, "refresh": refresh_command(profile), "classes": classes,
            "refresh_s": time.perf_counter() - t0}
    atomic_write_json(path, data)
    log(f"quality [{profile}]: stored values for {machine_class()} → {path}")
    return data


# --------------------------------------------------------------------------- the smoke model

SMOKE_STEPS = 400  # tokenizer and dynamics steps of the smoke bundle (~2 minutes on one core)
SMOKE_OVERRIDES = (f"train.steps={SMOKE_STEPS}", f"train.eval_every={SMOKE_STEPS}", f"train.ckpt_every={SMOKE_STEPS}",
                   "train.log_every=100", "train.threads=1", "train.precision=fp32", "seed=0")


def make_smoke_model(out: str | Path | None = None, work: str | Path | None = None,
                     log: Callable[[str], None] = print) -> dict:
    """Train the smoke-sized bundle `checkpoints/smoke/` from nothing, deterministically on one machine
    class: collect the smoke dataset (contractor, fixed world seeds), train the tokenizer, encode, train
    the dynamics, export. Numbers mean nothing; the gate only needs a model whose output depends on its
    context, actions and sampler. Returns the cards."""
    import tempfile

    from dreamer4.config_load import load_config
    from dreamer4.data.collect import collect
    from dreamer4.train.dynamics import train_dynamics
    from dreamer4.train.encode import encode_dataset
    from dreamer4.train.tokenizer import train_tokenizer
    from dreamer4.world_model import export_world_model

    out = Path(out) if out is not None else bundle_dir("smoke")
    with contextlib.ExitStack() as stack:
        work = Path(work) if work is not None else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        cfg = load_config("smoke", overrides=[*SMOKE_OVERRIDES, f"data_dir={work}/data", f"runs_dir={work}/runs"])
        collect(cfg, out=work / "data")
        train_tokenizer(cfg, run_dir=work / "tokenizer", data_dir=work / "data")
        encode_dataset(cfg, run_dir=work / "tokenizer", data_dir=work / "data", out=work / "latents")
        train_dynamics(cfg, run_dir=work / "dynamics", latents_dir=work / "latents", data_dir=work / "data")
        note = {"description": f"smoke-sized test fixture of the quality gate (`make smoke-model`): smoke profile, "
                               f"{SMOKE_STEPS} tokenizer and dynamics steps on the 6-episode smoke dataset; "
                               f"its numbers mean nothing", "recipe": list(SMOKE_OVERRIDES)}
        cards = export_world_model(work / "tokenizer", work / "dynamics", out, card_extra={"tokenizer": note,
                                                                                         "dynamics": note})
    log(f"smoke model → {out} (dynamics sha256 {cards['dynamics']['sha256'][:12]}…)")
    return cards

