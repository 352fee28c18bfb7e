r"""Force-Distributed Line Contact (FDLC): N points over the pad width joined by springs.

The paper's eqs. (1)-(3) for neighbours ``a, b``: ``r = p_b - p_a``, ``l = |r|``,
``n = r / l``, force on ``b`` ``f = -k (l - L) n - c ((v_b - v_a)' n) n`` and ``-f`` on ``a``,
with rest length ``L = d / (N - 1)``. In a step of length ``h`` the spring and damper act
implicitly on the next velocity, Gauss-Newton linearised at the current positions: with
``D v = n' (v_b - v_a)``,

.. math::

    H_c = \sum_{(a,b)} (k h^2 + c h) D^\top D, \qquad
    f_c = -\sum_{(a,b)} k (l - L) D^\top .
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from bilevel.errors import ConfigError
from contact_models.base import ContactModel, Coupling, positive


class FDLC(ContactModel):
    """``n_points >= 2`` points spread evenly over ``width``, neighbours joined by springs.

    Parameters
    ----------
    n_points : int
        N >= 2 (the paper uses 2).
    width : float
        Pad width d [m]; rest length of each spring is ``d / (N - 1)``.
    stiffness, damping : float
        Spring stiffness k [N/m] and damping c [N s/m] of each neighbour link.
    """

    name = "fdlc"
    parameters = ("n_points", "width", "stiffness", "damping")

    def __init__(self, n_points: int = 2, width: float = 0.005, stiffness: float = 1000.0,
                 damping: float = 10.0):
        integer = isinstance(n_points, (int, np.integer)) and not isinstance(n_points, bool)
        if not integer or n_points < 2:
            raise ConfigError(
                "contact_model.n_points", f"fdlc needs an integer >= 2, got {n_points!r}"
            )
        super().__init__(int(n_points), width)
        self.stiffness = float(stiffness)
        self.damping = float(damping)
        self.rest_length = self.width / (self.n_points - 1)

    @classmethod
    def from_config(cls, table: Mapping[str, Any]) -> FDLC:
        return cls(
            n_points=table.get("n_points", 2),
            width=positive(table, "width", 0.005),
            stiffness=positive(table, "stiffness", 1000.0, allow_zero=True),
            damping=positive(table, "damping", 10.0, allow_zero=True),
        )

    def coupling(self, p: np.ndarray, h: float) -> Coupling:
        N = self.n_points
        k2 = 2 * N
        H = np.zeros((k2, k2))
        f = np.zeros(k2)
        dH = np.zeros((k2, k2, k2))
        df = np.zeros((k2, k2))
        alpha = self.stiffness * h * h + self.damping * h
        for a in range(N - 1):
            b = a + 1
            r = p[b] - p[a]
            length = float(np.hypot(r[0], r[1]))
            if length <= 1e-12:
                raise ConfigError("state", f"FDLC points {a} and {b} coincide")
            n = r / length
            dn = (np.eye(2) - np.outer(n, n)) / length  # dn/dr
            S = np.zeros((k2, 2))  # D = S n, r = S' p
            S[2 * b : 2 * b + 2] = np.eye(2)
            S[2 * a : 2 * a + 2] = -np.eye(2)
            D = S @ n
            H += alpha * np.outer(D, D)
            f -= self.stiffness * (length - self.rest_length) * D
            dn_dp = dn @ S.T  # (2, 2N)
            dD_dp = S @ dn_dp  # (2N, 2N)
            dH += alpha * (np.einsum("ik,j->ijk", dD_dp, D) + np.einsum("i,jk->ijk", D, dD_dp))
            df -= self.stiffness * (np.outer(D, n @ S.T) + (length - self.rest_length) * dD_dp)
        return Coupling(H, f, dH, df)

    def __repr__(self) -> str:
        return (f"FDLC(n_points={self.n_points}, width={self.width}, "
                f"stiffness={self.stiffness}, damping={self.damping})")
