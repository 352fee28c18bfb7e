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

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from bilevel.errors import ConfigError
from bilevel.parameters import Parameter, PieceDerivatives
from contact_models.base import ContactModel, Coupling, PointGeometry, positive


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
    #: Most points: :meth:`coupling` builds a dense (2N, 2N, 2N) derivative tensor, 64 N^3
    #: bytes (17 MB at N = 64, 64 GB at N = 1000); checked before anything is allocated.
    max_points = 64

    def __init__(self, n_points: int = 2, width: float = 0.005, stiffness: float = 1000.0,
                 damping: float = 10.0):
        integer = isinstance(n_points, (int, np.integer)) and not isinstance(n_points, bool)
        if not integer or not 2 <= n_points <= self.max_points:
            raise ConfigError(
                "contact_model.n_points",
                f"fdlc needs an integer in [2, {self.max_points}], got {n_points!r} (each "
                f"step's spring derivatives take 64 N^3 bytes)",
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

    def coupling(self, p: np.ndarray, h: float, derivatives: bool = True) -> Coupling:
        """One 4x4 block per link ``(e, e+1)`` over ``[p_e, p_{e+1}]``, with derivatives."""
        N = self.n_points
        r = p[1:] - p[:-1]  # (E, 2), link e joins points e and e+1
        length = np.hypot(r[:, 0], r[:, 1])
        if np.any(length <= 1e-12):
            e = int(np.argmin(length))
            raise ConfigError("state", f"FDLC points {e} and {e + 1} coincide")
        n = r / length[:, None]
        # each link in its local coordinates [p_a (2), p_b (2)]: D = S n, r = S' p
        D = np.concatenate([-n, n], axis=1)  # (E, 4) = n @ S.T
        alpha = self.stiffness * h * h + self.damping * h
        stretch = self.stiffness * (length - self.rest_length)
        H = alpha * np.einsum("ea,eb->eab", D, D)
        f = -stretch[:, None] * D
        # link e acts on the contiguous pusher coordinates 2e .. 2e+3 (points e and e+1)
        cols = 2 * np.arange(N - 1)[:, None] + np.arange(4)[None, :]
        if not derivatives:
            return Coupling(cols, H, f, None, None)
        dn = (np.eye(2) - np.einsum("ei,ej->eij", n, n)) / length[:, None, None]  # dn/dr
        S = np.vstack([-np.eye(2), np.eye(2)])  # (4, 2)
        dD = np.einsum("ai,eij,bj->eab", S, dn, S)  # (E, 4, 4): dD/dp_local
        dH = alpha * (np.einsum("eak,eb->eabk", dD, D) + np.einsum("ea,ebk->eabk", D, dD))
        df = -self.stiffness * np.einsum("ea,eb->eab", D, D) - stretch[:, None, None] * dD
        return Coupling(cols, H, f, dH, df)

    # -- differentiable parameters (identification) -------------------------------------
    differentiable = (
        Parameter("stiffness", "contact_model", 0.0, math.inf, "N/m",
                  "spring stiffness k of each neighbour link"),
        Parameter("damping", "contact_model", 0.0, math.inf, "N s/m",
                  "damping c of each neighbour link"),
    )

    def piece_derivatives(self, geometry: PointGeometry, points: np.ndarray, h: float,
                          mu: float, names: Sequence[str]) -> PieceDerivatives:
        r"""Coupling derivatives: with ``alpha = k h^2 + c h`` and ``D`` the link row,

        .. math::

            \frac{\partial H_c}{\partial k} = h^2 D^\top D,\quad
            \frac{\partial f_c}{\partial k} = -(l - L) D^\top,\quad
            \frac{\partial H_c}{\partial c} = h D^\top D,\quad
            \frac{\partial f_c}{\partial c} = 0;

        the cone rows do not depend on them.
        """
        self._check_differentiable(names)
        coupling = self.coupling(points, h, derivatives=False)  # checks the points apart
        r = points[1:] - points[:-1]
        length = np.hypot(r[:, 0], r[:, 1])
        n = r / length[:, None]
        D = np.concatenate([-n, n], axis=1)  # (E, 4)
        DD = np.einsum("ea,eb->eab", D, D)
        E, p = D.shape[0], len(names)
        dH = np.zeros((E, 4, 4, p))
        df = np.zeros((E, 4, p))
        for j, name in enumerate(names):
            if name == "stiffness":
                dH[..., j] = h * h * DD
                df[..., j] = -(length - self.rest_length)[:, None] * D
            else:  # damping
                dH[..., j] = h * DD
        return PieceDerivatives(p, coupling.cols, dH, df, np.zeros((0, 3), dtype=np.intp),
                                None, None)

    def __repr__(self) -> str:
        return (f"FDLC(n_points={self.n_points}, width={self.width}, "
                f"stiffness={self.stiffness}, damping={self.damping})")
