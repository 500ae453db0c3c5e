"""Markdown of a `dreamer4 compare A B` record (`compare.json`, `dreamer4.experiments.compare`): from the
record only — it imports nothing that produced it. `python -m dreamer4.report.compare DIR/compare.json`
re-renders a record."""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROWS = (("psnr", "PSNR (dB), mean over windows and steps", "{:+.3f}", "{:.3f}"),
        ("ssim", "SSIM", "{:+.4f}", "{:.4f}"),
        ("fvd", "FVD (I3D)", "{:+.1f}", "{:.1f}"),
        ("kvd", "KVD (I3D)", "{:+.3f}", "{:.3f}"))


def _model(r: dict) -> str:
    extra = " — **interim model, not the golden recipe**" if r.get("interim") else ""
    where = r.get("path") or r.get("dynamics_run")
    return (f"`{r['spec']}` ({r['kind']}: `{where}`; dynamics config `{r.get('config_hash')}`, {r.get('steps')} steps, "
            f"K = {r['sampling_steps']}, {r['prediction']}-prediction{', shortcut' if r.get('shortcut') else ''}; "
            f"{r['params']['dynamics'] / 1e6:.2f}M + {r['params']['tokenizer'] / 1e6:.2f}M parameters){extra}")


def render(rec: dict) -> str:
    p, m = rec["protocol"], rec["metrics"]
    lines = [f"# `dreamer4 compare` — A vs B ({rec['profile']} profile)", "",
             f"- A: {_model(rec['a'])}", f"- B: {_model(rec['b'])}", "",
             f"Same N = {p['windows']} holdout windows for both ({p['frames']}), {p['context']} context frames, "
             f"{p['horizon']} generated frames from the recorded actions, generation seed {p['seed']}, fp32, one "
             f"thread; FVD/KVD on one {p['horizon']}-frame clip per window against the recorded clips "
             f"({p['fvd_extractor']}). Differences are A − B with 95% paired-bootstrap intervals over windows "
             f"({p['resamples']} resamples; FVD {p['fvd_resamples']}); FPS is the ratio A / B with a t-interval "
             f"over alternating repeats. Machine class {rec['machine_class']}, commit "
             f"`{str(rec['provenance'].get('git_commit'))[:12]}`, {rec['wall_s'] / 60:.1f} min.", "",
             "| metric | A | B | A − B | 95% interval | verdict |", "|---|---|---|---|---|---|"]
    for key, name, dfmt, vfmt in ROWS:
        e = m[key]
        lines.append(f"| {name} | {vfmt.format(e['a'])} | {vfmt.format(e['b'])} | {dfmt.format(e['diff'])} | "
                     f"[{dfmt.format(e['ci95'][0])}, {dfmt.format(e['ci95'][1])}] | {e['verdict']} |")
    if "fps" in m:
        f = m["fps"]
        lines.append(f"| FPS, normalized (K = {f['steps_a']} vs {f['steps_b']}, decode, batch 1) | {f['a']:.3f} | "
                     f"{f['b']:.3f} | ×{f['ratio']:.2f} | [×{f['ci95'][0]:.2f}, ×{f['ci95'][1]:.2f}] | {f['verdict']} |")
        lines += ["", f"FPS: {f['repeats']} alternating repeats of {f['frames']} frames; raw median "
                      f"{f['raw_fps_a']:.1f} vs {f['raw_fps_b']:.1f} FPS at one thread ({f['unit']} above)."]
    lines += ["", "PSNR / SSIM per generated step (A − B, 95% interval):", "",
              "| step | PSNR A − B | interval | SSIM A − B | interval |", "|---|---|---|---|---|"]
    for t, (ps, ss) in enumerate(zip(m["psnr"]["by_step"], m["ssim"]["by_step"])):
        lines.append(f"| {t + 1} | {ps['diff']:+.3f} | [{ps['ci95'][0]:+.3f}, {ps['ci95'][1]:+.3f}] | "
                     f"{ss['diff']:+.4f} | [{ss['ci95'][0]:+.4f}, {ss['ci95'][1]:+.4f}] |")
    lines += ["", f"Verdicts: \"A better\" / \"A worse\" when the interval excludes 0 (×1 for FPS), otherwise "
                  f"\"no detectable difference at this N\" (N = {p['windows']}). FVD at N ≪ 400 is biased upward "
                  f"for both models alike; KVD is unbiased.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    print(render(json.loads(Path(sys.argv[1]).read_text())), end="")
