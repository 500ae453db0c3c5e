"""fig:openl — rollout strip: recorded holdout frames above the frames the world model generates
from the same context and the same actions.

Input: `results/actgen/<profile>/frames/<row>.{npz,json}` (written with each row's result by
`make table-actgen`, `dreamer4.experiments.actgen.write_frames`: a few holdout windows per domain,
the last context frame, the recorded and the generated frames, the actions) and the rows' result
JSON (the frames must come from the current result: same config hash). Output:
`<out>/<profile>/fig_openl.{png,pdf}`.

Per window (one per domain by default): the holdout row, then one row per model — by default the
all-actions model (given the recorded actions) and the no-action model (given none), which shows
what the action conditioning adds. The first column is the last context frame.

    python -m paper_figs.fig_openl --profile small [--rows actions_all,actions_0h] [--windows 1] [--every 1]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from paper_figs import common, style

ROWS = ("actions_all", "actions_0h")
GAP = 2  # pixels between frames


def load(results: str | Path = "results", profile: str = "small", rows=ROWS, overrides=()) -> dict:
    """{"profile", "rows": [ResolvedRow], "frames": {row: {array: ndarray}}, "meta": {row: sidecar}}."""
    from dreamer4.experiments.actgen import FRAMES_FORMAT, frames_path

    spec, resolved, records, _, _ = common.actgen_records(profile, results, overrides, need=rows)
    by_id = {r.id: r for r in resolved}
    frames, meta = {}, {}
    for rid in rows:
        path = frames_path(results, spec.spec, profile, rid)
        side = path.with_suffix(".json")
        if not (path.is_file() and side.is_file()):
            raise common.missing(path, "not found (rows measured before frames were kept need re-measuring: "
                                       "delete their result JSON)", "actgen", profile)
        info = json.loads(side.read_text())
        if info.get("format") != FRAMES_FORMAT or info.get("config_hash") != records[rid]["config_hash"]:
            raise common.missing(path, f"is not from the current result of {rid} (config "
                                       f"{info.get('config_hash')} ≠ {records[rid]['config_hash']})", "actgen", profile)
        with np.load(path) as f:
            frames[rid] = {k: f[k] for k in f.files}
        meta[rid] = info
    first = meta[rows[0]]["windows"]
    if any(meta[rid]["windows"] != first for rid in rows):
        raise common.missing(f"frames of {', '.join(rows)}", "hold different windows", "actgen", profile)
    return {"profile": profile, "rows": [by_id[rid] for rid in rows], "frames": frames, "meta": meta}


def _pick(windows: list[dict], per_domain: int) -> list[int]:
    seen: dict[str, int] = {}
    out = []
    for i, w in enumerate(windows):
        if seen.get(w["domain"], 0) < per_domain:
            out.append(i)
            seen[w["domain"]] = seen.get(w["domain"], 0) + 1
    return out


def montage(strips: list[np.ndarray], context: list[np.ndarray | None]) -> np.ndarray:
    """Rows of frames (T, h, w, 3) each, an optional context frame in front → one white-gapped image."""
    T, h, w, _ = strips[0].shape
    has_ctx = any(c is not None for c in context)
    cols = T + has_ctx
    img = np.full((len(strips) * (h + GAP) - GAP, cols * (w + GAP) - GAP + (2 * GAP if has_ctx else 0), 3), 255,
                  np.uint8)
    for r, (strip, ctx) in enumerate(zip(strips, context)):
        y = r * (h + GAP)
        if ctx is not None:
            img[y:y + h, :w] = ctx
        for t in range(T):
            x = (t + has_ctx) * (w + GAP) + (2 * GAP if has_ctx else 0)
            img[y:y + h, x:x + w] = strip[t]
    return img


def plot(data: dict, per_domain: int = 1, every: int = 1):
    import matplotlib.pyplot as plt

    style.apply()
    rows = data["rows"]
    first = data["meta"][rows[0].id]
    picks = _pick(first["windows"], per_domain)
    H, C = first["horizon"], first["context"]
    steps = np.arange(0, H, every)
    truth = data["frames"][rows[0].id]["truth"]
    h, w = truth.shape[2:4]
    cols = len(steps) + (C > 0)
    n_rows = 1 + len(rows)
    aspect = (n_rows * (h + GAP)) / (cols * (w + GAP) + 2 * GAP)
    fig, axes = plt.subplots(len(picks), 1, figsize=(style.TEXT_WIDTH, len(picks) * style.TEXT_WIDTH * aspect * 0.93
                                                       + 0.35), squeeze=False)
    for k, (ax, i) in enumerate(zip(axes[:, 0], picks)):
        f0 = data["frames"][rows[0].id]
        ctx = f0["context"][i] if "context" in f0 else None
        strips = [f0["truth"][i, steps]] + [data["frames"][r.id]["generated"][i, steps] for r in rows]
        ax.imshow(montage(strips, [ctx] + [None] * len(rows)), interpolation="nearest")
        ax.grid(False)
        for side in ax.spines.values():
            side.set_visible(False)
        ax.set_yticks([r * (h + GAP) + h / 2 for r in range(n_rows)],
                      ["Holdout"] + [r.name.split(" (")[0] for r in rows])
        ax.tick_params(length=0)
        ax.set_ylabel(first["windows"][i]["domain"], fontsize=7)
        off = (w + 2 * GAP) if C > 0 else 0
        xs = [off + j * (w + GAP) + w / 2 for j in range(len(steps))]
        if k == 0:
            ax.xaxis.set_ticks_position("top")
            ax.set_xticks(([w / 2] if C > 0 else []) + xs, (["ctx"] if C > 0 else []) + [str(t + 1) for t in steps])
            ax.set_xlabel("Generated step", labelpad=2)
            ax.xaxis.set_label_position("top")
        else:
            ax.set_xticks([])
    given = "; ".join(f"{r.name.split(' (')[0]}: given {'the recorded' if data['meta'][r.id]['eval_actions'] else 'no'}"
                      f" actions" for r in rows)
    ctx = f"ctx: the last of {C} recorded context frames every model starts from; " if C else ""
    fig.text(0.5, 0.0, f"{ctx}{given}; profile {data['profile']}", ha="center", va="top", fontsize=6, color="0.35")
    fig.tight_layout(h_pad=0.4)
    return fig


def main(argv=None) -> int:
    def configure(p):
        p.add_argument("--rows", default=",".join(ROWS), help="actgen rows to show under the holdout frames")
        p.add_argument("--windows", type=int, default=1, help="windows per domain (default: %(default)s)")
        p.add_argument("--every", type=int, default=1, help="show every n-th generated step (default: %(default)s)")

    def run(args):
        data = load(args.results, args.profile, tuple(r for r in args.rows.split(",") if r), args.overrides)
        return style.save(plot(data, args.windows, args.every), common.out_dir(args), "fig_openl")

    return common.cli(run, __doc__, argv, configure)


if __name__ == "__main__":
    sys.exit(main())
