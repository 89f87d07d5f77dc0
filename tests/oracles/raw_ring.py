"""Plain-numpy twins of the alarm raw-window ring (:mod:`locomon_edge.pipeline.raw_ring`): slice
copies where the kernels loop sample by sample, the independent formulation the kernels are
tested against."""

from __future__ import annotations

import numpy as np


def counts_numpy(values: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """The int16 counts of ``values`` (rows x channels): clip(rint(v / scale), -32767, 32767),
    -32768 where not finite."""
    with np.errstate(invalid="ignore", divide="ignore"):
        v = values / scale
    fin = np.isfinite(v)
    return np.where(fin, np.clip(np.rint(np.where(fin, v, 0.0)), -32767, 32767), -32768).astype(np.int16)


def ring_add_numpy(ring, block) -> None:
    """What ``ring.add(block)`` does: keep the block's last ``ring.n`` samples."""
    idx = block.sample_index[-ring.n :]
    if len(idx) == 0:
        return
    slots = idx % ring.n
    ring.counts[slots] = counts_numpy(np.asarray(block.values[-ring.n :], np.float64), ring.scale)
    ring.index[slots] = idx


def ring_window_numpy(ring, first: int, last: int) -> tuple[np.ndarray, np.ndarray]:
    """What ``ring.window(first, last)`` returns."""
    want = np.arange(first, last + 1)
    slots = want % ring.n
    ok = ring.index[slots] == want
    return want[ok], ring.counts[slots[ok]]
