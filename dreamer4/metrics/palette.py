"""Does a generated frame keep its domain's palette? (issue 18: "the nether keeps its palette for 16 frames").

The nether is the overworld's textures recoloured (`dreamer4.envs.crafter.NETHER_PALETTE`), so the two
domains differ in colour, not layout. A frame's palette is its joint RGB histogram (`bins` levels per
channel, normalised to sum 1); a frame is assigned the domain of its nearest reference frame (real frames of
each domain, from other episodes) in Hellinger distance — the largest Bhattacharyya coefficient, a dot
product of square-rooted histograms. A nearest-mean rule was tried first: it put 21% of real overworld
holdout frames (dark caves, night) nearer the nether's mean; the nearest frame puts 100% of both domains'
right (bins 8, 1,024 training frames per domain as references). Per generated step, the share of windows
assigned their own domain, with its exact (Clopper–Pearson) interval, is the palette statistic; real frames
give its ceiling.
"""

from __future__ import annotations

import numpy as np

BINS = 8  # levels per channel: 512 colour cells, coarse enough that texture noise does not move a frame


def colour_histogram(frames, bins: int = BINS) -> np.ndarray:
    """(..., H, W, 3) uint8 → (..., bins³) float64, each frame's joint RGB histogram summing to 1."""
    x = np.asarray(frames)
    if x.dtype != np.uint8 or x.ndim < 3 or x.shape[-1] != 3:
        raise ValueError(f"colour_histogram wants uint8 frames (..., H, W, 3), got {x.dtype} {x.shape}")
    q = (x.astype(np.int64) * bins) // 256  # level of each channel, 0..bins-1
    cell = (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]
    flat = cell.reshape(-1, cell.shape[-2] * cell.shape[-1])
    hist = np.zeros((len(flat), bins ** 3))
    np.add.at(hist, (np.arange(len(flat))[:, None], flat), 1.0)
    return (hist / flat.shape[1]).reshape(*x.shape[:-3], bins ** 3)


def references(real: dict[str, np.ndarray], bins: int = BINS) -> dict[str, np.ndarray]:
    """{domain: real frames (..., H, W, 3)} → {domain: (frames, bins³) square-rooted histograms}."""
    return {d: np.sqrt(colour_histogram(f, bins).reshape(-1, bins ** 3)) for d, f in real.items()}


def assign(frames, refs: dict[str, np.ndarray]) -> np.ndarray:
    """The domain of each frame's nearest reference frame (Hellinger): (..., H, W, 3) → (...) str."""
    names = sorted(refs)
    bins = round(refs[names[0]].shape[1] ** (1 / 3))
    h = np.sqrt(colour_histogram(frames, bins))
    q = h.reshape(-1, h.shape[-1])
    best = np.stack([np.concatenate([(q[i:i + 1024] @ refs[n].T).max(axis=1) for i in range(0, len(q), 1024)])
                     for n in names], axis=-1)  # Bhattacharyya coefficient of the nearest reference
    return np.asarray(names)[best.argmax(axis=-1)].reshape(h.shape[:-1])


def palette_kept(frames, domain: str, refs: dict[str, np.ndarray], level: float = 0.95) -> dict:
    """Per step of clips (N, T, H, W, 3): how many of the N windows are assigned `domain`, the share and
    its Clopper–Pearson interval; `min_share` over the steps."""
    from dreamer4.data.terminations import clopper_pearson

    hits = (assign(frames, refs) == domain).sum(axis=0)  # (T,)
    n = int(np.asarray(frames).shape[0])
    return {"windows": n, "in_domain_by_step": hits.astype(int).tolist(), "share_by_step": (hits / n).tolist(),
            "ci_by_step": [list(clopper_pearson(int(k), n, level)) for k in hits],
            "min_share": float(hits.min() / n)}
