"""Small checks on the hot path of every time step."""

from __future__ import annotations

import math

import numpy as np


def all_finite(v: np.ndarray) -> bool:
    """Whether every entry of the 1-D float array ``v`` is finite.

    ``math.fsum`` of its entries in one pass (several times faster than ``np.isfinite(v)
    .all()`` on the short state and control vectors): the exact sum of finite numbers is
    finite unless it overflows, which ``fsum`` raises, as it does for ``inf - inf``; an inf
    or NaN entry makes the sum inf or NaN. The raised cases are decided by numpy.
    """
    try:
        return math.isfinite(math.fsum(v.tolist()))
    except (OverflowError, ValueError):
        return bool(np.isfinite(v).all())
