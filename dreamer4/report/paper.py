"""The paper's own numbers, for the side-by-side columns — PAPER VALUES, NOT OURS.

Transcribed from the LaTeX source (`paper/dreamer4.tex`, `tab:ablations`, lines ~821–860 and the
text after it). The cascade spec (`ablations/cascade.yaml`) carries the same numbers per row, next
to each row's overrides; a test checks the two transcriptions against each other and, where the
source is available, against the table in the .tex itself, so a typo in either is caught.

Protocol of these numbers (paper §4.4): each model trained for 48 hours on TPU-v5p (the training
hardware of §4; per-row device counts not given), then 1024 videos of 384 frames generated without
context with actions from a fixed behavioural-cloning policy, cut into 16-frame chunks, FVD against
the holdout set; inference FPS on a single H100. fig:nfe has no numbers in the source (its image is
not included), only its caption's claim, so there is no table for it here.
"""

from __future__ import annotations

SOURCE = "Hafner et al., Training Agents Inside of Scalable World Models (Dreamer 4), tab:ablations"

# Row name (exactly as in the table, LaTeX math spelled as in the spec) →
# (train step seconds, inference FPS, FVD).
TAB_ABLATIONS: dict[str, tuple[float, float, float]] = {
    "Diffusion Forcing Transformer": (9.8, 0.8, 306),
    "+ Fewer sampling steps (K=4)": (9.8, 9.1, 875),
    "+ Shortcut model": (9.8, 9.1, 329),
    "+ X-Prediction": (9.8, 9.1, 326),
    "+ X-Loss": (9.8, 9.1, 151),
    "+ Ramp weight": (9.8, 9.1, 102),
    "+ Alternating batch lengths": (1.5, 9.1, 80),
    "+ Long context every 4 layers": (0.6, 18.9, 70),
    "+ GQA": (0.5, 23.2, 71),
    "+ Time factorized long context": (0.4, 30.1, 91),
    "+ Register tokens": (0.5, 28.9, 91),
    "+ More spatial tokens (N_z=128)": (0.8, 25.7, 66),
    "+ More spatial tokens (N_z=256)": (1.7, 21.4, 57),
}
TAB_ABLATIONS_METRICS = ("train_step_s", "fps", "fvd")

# The text after the table: "124 for the complete architecture with v-space prediction and losses"
# (not a row of the table; quoted for reference only).
FVD_FINAL_ARCH_V_SPACE = 124

HARDWARE = {
    "ablations": "paper: train steps on TPU-v5p (48 h per row); inference FPS on 1× H100; "
                 "FVD over 1024 videos × 384 frames = 24576 16-frame chunks",
}
FVD_CHUNKS = {"ablations": 1024 * 384 // 16}


def paper_rows(experiment: str) -> dict[str, dict[str, float]]:
    """{row name: {metric: value}} of the paper for `experiment` ({} where the paper gives none)."""
    if experiment != "ablations":
        return {}
    return {name: dict(zip(TAB_ABLATIONS_METRICS, values)) for name, values in TAB_ABLATIONS.items()}
