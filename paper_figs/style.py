"""The figures' one style: sizes, fonts, colours, and how a figure is saved (PNG + PDF).

Sizes are for a two-column paper: single-panel figures are `COLUMN_WIDTH` wide, multi-panel ones
`TEXT_WIDTH`; fonts are 7–8 pt at that size, so they stay legible when the PDF is included at
100%. Colours are the Okabe–Ito palette (readable with the common colour-vision deficiencies) and
are keyed by what they stand for, so one agent or one method has one colour in every figure. The
paper's own numbers are drawn hollow / hatched and say "paper" in the legend.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib as mpl

COLUMN_WIDTH = 3.3  # inches: one column
TEXT_WIDTH = 6.75  # inches: both columns

RC = {
    "font.size": 8, "axes.titlesize": 8, "axes.labelsize": 8, "legend.fontsize": 7, "xtick.labelsize": 7,
    "ytick.labelsize": 7, "figure.titlesize": 8, "font.family": "sans-serif",
    "axes.spines.top": False, "axes.spines.right": False, "axes.linewidth": 0.6,
    "axes.grid": True, "grid.linewidth": 0.4, "grid.alpha": 0.35, "axes.axisbelow": True,
    "xtick.major.width": 0.6, "ytick.major.width": 0.6, "xtick.major.size": 2.5, "ytick.major.size": 2.5,
    "lines.linewidth": 1.3, "lines.markersize": 4, "errorbar.capsize": 2, "patch.linewidth": 0.5,
    "legend.frameon": False, "legend.handlelength": 1.6, "legend.columnspacing": 1.0,
    "figure.dpi": 150, "savefig.dpi": 300, "savefig.bbox": "tight", "savefig.pad_inches": 0.02,
    "pdf.fonttype": 42, "ps.fonttype": 42,  # embed TrueType: text stays text in the PDF
}

# Okabe–Ito
BLUE, ORANGE, SKY, GREEN, YELLOW, NAVY, VERMILLION, PURPLE, GREY, BLACK = (
    "#0072B2", "#E69F00", "#56B4E9", "#009E73", "#F0E442", "#004C7A", "#D55E00", "#CC79A7", "#999999", "#000000")

COLORS = {
    # fig:nfe
    "shortcut_forcing": GREEN, "diffusion_forcing": BLUE,
    # fig:actgen
    "psnr": BLUE, "ssim": ORANGE,
    # the diamond rows (ablations/diamond.yaml ids): references grey/black, no-task variants lighter
    "random": GREY, "contractor": BLACK, "bc_notask": SKY, "bc": BLUE, "wm_bc_notask": PURPLE,
    "wm_bc": VERMILLION, "dreamer4": GREEN,
}
PAPER = {"fill": False, "hatch": "////", "linestyle": "--", "marker_face": "white"}  # how paper values look


def apply() -> None:
    """Set the style for every figure made after this call."""
    mpl.rcParams.update(RC)


def color(key: str) -> str:
    return COLORS.get(key, GREY)


def save(fig, out_dir: str | Path, name: str) -> list[Path]:
    """`<out_dir>/<name>.png` and `.pdf`; metadata without dates, so reruns give identical PDFs."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{name}.png", out_dir / f"{name}.pdf"]
    fig.savefig(paths[0], metadata={"Software": None})
    fig.savefig(paths[1], metadata={"Creator": None, "Producer": None, "CreationDate": None})
    return paths
