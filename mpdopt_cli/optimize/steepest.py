"""Steepest descent: ``d_k = -P(g_k)``, the projected negative gradient."""

from __future__ import annotations

import numpy as np

from .base import Direction


class SteepestDescent(Direction):
    """Steepest descent; the trial step follows Nocedal & Wright (3.60)."""

    name = "sd"
    wolfe_c2 = 0.1

    def direction(self, x, g, pg, free) -> np.ndarray:
        return -pg
