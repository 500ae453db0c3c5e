"""tab:inference — parameters, resolution, context and interactive FPS of our world models, beside
the paper's table.

Input: `results/ablations/<profile>/<row>.json` (`make table-ablations`): every cascade row with a
current result is one of our models (the last row is the profile's final design). Parameters =
tokenizer + dynamics (as the paper's "2B" = 400M + 1.6B); FPS = the cascade's interactive FPS
(batch 1, KV cache, K sampling steps per frame, decoded to pixels) on the machine named in the
Device column. Crafter has no wall-clock frame rate, so our context is in frames (the paper's in
seconds at 20 FPS: 9.6 s = 192 frames). The paper's rows are labelled `paper:`; its Success
column (human-driven tasks, 16 of them) has no counterpart here and is left out.
Output: `<out>/<profile>/tab_inference.{md,tex,csv}`.

    python -m paper_figs.tab_inference --profile small [--results results] [--out results/figures]
"""

from __future__ import annotations

import sys
from pathlib import Path

from paper_figs import common

# PAPER VALUES, NOT OURS: tab:inference of the paper (dreamer4.tex, lines 704–710), on one H100 each.
# (model, parameters, resolution W×H, context, FPS); None = "---" in the paper.
PAPER_TAB_INFERENCE = (
    ("MineWorld", "1.2B", "384×224", "0.8 s", "2"),
    ("Lucid-v1", "1.1B", "640×360", "1.0 s", "44"),
    ("Oasis (small)", "500M", "640×360", "1.6 s", "20"),
    ("Oasis (large)", None, "360×360", "1.6 s", "~5"),
    ("Dreamer 4", "2B", "640×360", "9.6 s", "21"),
)
PAPER_K = {"Dreamer 4": "4"}  # sampling steps per frame (§4.4: the shortcut model at K = 4)


def human(n: float | None) -> str:
    if n is None:
        return "—"
    for div, unit in ((1e9, "B"), (1e6, "M"), (1e3, "K")):
        if n >= div:
            return f"{n / div:.1f}{unit}"
    return f"{n:.0f}"


def device_of(rec: dict) -> str:
    m = rec["metrics"]
    fps = m.get("fps_detail", {})
    dev = m.get("device") or fps.get("device") or "?"
    threads = fps.get("threads", m.get("threads"))
    return ("1× " + dev) if dev != "cpu" else f"CPU, {threads} thread{'s' if threads != 1 else ''}"


def load(results: str | Path = "results", profile: str = "small", overrides=()) -> dict:
    spec, rows, records = common.cascade_records("ablations", profile, results, overrides)
    return {"profile": profile, "rows": [r for r in rows if r.id in records], "last": rows[-1].id,
            "records": records}


def build(data: dict):
    """A `dreamer4.report.tables.Table`: our rows, then the paper's."""
    from dreamer4.report.tables import Table

    header = ["Model", "Parameters (tok. + dyn.)", "Resolution", "Context", "K", "FPS", "Device"]
    csv_header = ["model", "tokenizer_params", "dynamics_params", "width", "height", "context_frames", "steps", "fps",
                  "fps_spread", "device"]
    cells, raw = [], []
    for row in data["rows"]:
        rec = data["records"][row.id]
        m, cfg = rec["metrics"], rec["config"]
        tok = (m.get("tokenizer") or {}).get("params")
        dyn = (m.get("train") or {}).get("params") or (rec.get("row", {}).get("model") or {}).get("params")
        width = cfg["tokenizer"]["image_size"]
        height = cfg["tokenizer"].get("image_height") or width
        C = cfg["dynamics"]["transformer"]["context"]
        K = (m.get("fps_detail") or {}).get("steps", cfg["sampling"]["steps"])
        total = (tok or 0) + (dyn or 0) if (tok or dyn) else None
        name = row.name + (" (final design)" if row.id == data["last"] else "")
        spread = m.get("fps_spread")
        cells.append([name, f"{human(total)} ({human(tok)} + {human(dyn)})", f"{width}×{height}", f"{C} frames",
                      str(K), f"{m['fps']:.1f}" + (f" ± {spread:.1f}" if spread else ""), device_of(rec)])
        raw.append([name, tok, dyn, width, height, C, K, m["fps"], spread, device_of(rec)])
    for name, params, res, ctx, fps in PAPER_TAB_INFERENCE:
        cells.append([f"paper: {name}", params or "—", res, ctx, PAPER_K.get(name, "—"), fps, "1× H100"])
        raw.append([f"paper: {name}", None, None, *map(int, res.split("×")), None, PAPER_K.get(name), None, None,
                    "H100"])
    recs = {r.id: data["records"][r.id] for r in data["rows"]}
    notes = [f"Ours: profile {data['profile']}, the cascade's interactive FPS (batch 1, KV cache, K steps per frame, "
             f"decoded to pixels); context in frames (Crafter has no wall-clock frame rate)."]
    notes += common.provenance_lines(recs)
    notes.append("Paper (tab:inference): FPS on one H100; context in seconds at the dataset's 20 FPS "
                 "(Dreamer 4: 192 frames); its Success column (human-driven tasks) has no counterpart here.")
    return Table(title=f"inference (tab:inference), profile {data['profile']}", header=header, rows=cells,
                 csv_header=csv_header, csv_rows=raw, notes=notes)


def write(table, out_dir: Path) -> list[Path]:
    from dreamer4.io import atomic_write_text
    from dreamer4.report.tables import to_csv, to_latex, to_markdown

    tex = to_latex(table).replace("dreamer4 cascade table", "paper_figs/tab_inference.py")
    return [atomic_write_text(out_dir / "tab_inference.md", to_markdown(table)),
            atomic_write_text(out_dir / "tab_inference.tex", tex),
            atomic_write_text(out_dir / "tab_inference.csv", to_csv(table))]


def main(argv=None) -> int:
    def run(args):
        table = build(load(args.results, args.profile, args.overrides))
        paths = write(table, common.out_dir(args))
        print(paths[0].read_text(), end="")
        return paths

    return common.cli(run, __doc__, argv)


if __name__ == "__main__":
    sys.exit(main())
