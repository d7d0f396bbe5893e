"""Training-time occluders: fresh black rectangles on current images that have none.

The dataset's occluders are black rectangles pasted on the rendered frame (``apply_occluders`` in
src/core/render/mod.rs), so adding one to a stored image is the same operation as the dataset's,
with a new rectangle every epoch. Drawn from the dataset's own occluder model (sizes from its
``meta.json``), on the box-sum grid: corners and sizes are whole cells of ``factor`` pixels.
"""

from __future__ import annotations

import numpy as np


class Occluders:
    """Adds a rectangle to each clear current image with ``probability`` (0 draws nothing)."""

    def __init__(self, meta: dict, factor: int, probability: float, seed: int):
        if not 0.0 <= probability <= 1.0:
            raise ValueError(f"occluder probability = {probability}, expected 0..1")
        lo_px, hi_px = meta["config"]["augment"]["occluder_size_px"]
        self.size_cells = (max(1, lo_px // factor), max(1, hi_px // factor))
        self.probability = probability
        self.rng = np.random.default_rng(seed)

    def apply(self, sums: np.ndarray, occluded: np.ndarray) -> np.ndarray:
        """(N, 3, h, w) box sums (a copy is returned) and whether each already has an occluder."""
        if self.probability == 0.0 or len(sums) == 0:
            return sums
        out = sums.copy()
        _, _, h, w = out.shape
        lo, hi = self.size_cells
        draw = self.rng.random(len(out)) < self.probability
        for i in np.flatnonzero(draw & ~occluded):
            rw, rh = min(int(self.rng.integers(lo, hi + 1)), w), min(int(self.rng.integers(lo, hi + 1)), h)
            x, y = int(self.rng.integers(0, w - rw + 1)), int(self.rng.integers(0, h - rh + 1))
            out[i, :, y:y + rh, x:x + rw] = 0
        return out
