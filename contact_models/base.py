r"""What a contact model contributes to one time step's cone program.

A contact model owns the pusher points: how many there are, where they sit on the pad,
how their masses are split, what couples them (springs, dampers) and the contact cone of
each point against the object. It returns program pieces and their derivatives; it never
solves anything and knows nothing of the solver.

The pieces, for pusher positions ``p`` (N, 2) and step ``h``:

- coupling: a quadratic term ``1/2 v_p' H_c v_p`` and a force ``f_c`` on the pusher
  velocities ``v_p`` (2N), with ``dH_c/dp`` (2N, 2N, 2N) and ``df_c/dp`` (2N, 2N);
- contact cones: for each point, rows ``g_i + G_i v in K_i`` built from the object's
  geometry at that point (signed distance ``phi``, normal and tangential velocity rows
  ``J_n``, ``J_t``), with derivatives; the default is Anitescu's planar cone
  ``(phi/h + J_n v, mu J_t v) in SOC(2)``, emitted in its exact polyhedral form
  ``phi/h + J_n v +- mu J_t v >= 0`` (two orthant rows, so QP solvers take it too) with
  duals ``l+, l-``: normal impulse ``l+ + l-``, tangential impulse ``mu (l+ - l-)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from bilevel.errors import ConfigError


@dataclass
class Coupling:
    """Quadratic coupling on pusher velocities, with derivatives w.r.t. positions."""

    H: np.ndarray  # (2N, 2N)
    f: np.ndarray  # (2N,) force [N]
    dH: np.ndarray | None  # (2N, 2N, 2N): dH[:, :, k] = dH/dp_k; None if not asked for
    df: np.ndarray | None  # (2N, 2N): df[:, k] = df/dp_k


@dataclass
class PointGeometry:
    """The object's contact geometry at each pusher point, over generalized velocity v.

    ``v`` is ``[v_object (n_obj), v_1 (2), ..., v_N (2)]``; derivatives are with respect to
    the configuration ``q`` with the same layout.
    """

    phi: np.ndarray  # (N,) signed distance [m]
    Jn: np.ndarray  # (N, nv) normal velocity rows
    Jt: np.ndarray  # (N, nv) tangential velocity rows
    dphi: np.ndarray | None  # (N, nq); None when derivatives were not asked for
    dJn: np.ndarray | None  # (N, nv, nq)
    dJt: np.ndarray | None  # (N, nv, nq)


@dataclass
class ConeRows:
    """Rows ``g + G v`` in the product of ``cones``, with derivatives w.r.t. q."""

    G: np.ndarray  # (r, nv)
    g: np.ndarray  # (r,)
    dG: np.ndarray | None  # (r, nv, nq); None when the geometry carries no derivatives
    dg: np.ndarray | None  # (r, nq)
    cones: list[tuple[str, int]]


class ContactModel:
    """Base class of contact models; subclasses set ``name`` and override what differs.

    Subclasses list the config keys they read in ``parameters`` (keys of the
    ``[contact_model]`` table) and build themselves in :meth:`from_config`.
    """

    name: ClassVar[str] = ""
    parameters: ClassVar[tuple[str, ...]] = ()

    def __init__(self, n_points: int, width: float = 0.0):
        self.n_points = int(n_points)
        self.width = float(width)

    @classmethod
    def from_config(cls, table: Mapping[str, Any]) -> ContactModel:
        raise NotImplementedError

    # -- geometry of the pad -------------------------------------------------------------
    def offsets(self) -> np.ndarray:
        """(N,) positions of the points along the pad, centred on 0 [m]."""
        if self.n_points == 1:
            return np.zeros(1)
        return np.linspace(-self.width / 2, self.width / 2, self.n_points)

    def mass_fractions(self) -> np.ndarray:
        """(N,) share of the pusher mass carried by each point (equal split)."""
        return np.full(self.n_points, 1.0 / self.n_points)

    # -- program pieces --------------------------------------------------------------------
    def coupling(self, p: np.ndarray, h: float, derivatives: bool = True) -> Coupling:
        """No coupling by default. ``derivatives=False``: ``dH, df`` may be None."""
        k = 2 * self.n_points
        if not derivatives:
            return Coupling(np.zeros((k, k)), np.zeros(k), None, None)
        return Coupling(np.zeros((k, k)), np.zeros(k), np.zeros((k, k, k)), np.zeros((k, k)))

    def contact_cones(self, geometry: PointGeometry, h: float, mu: float) -> ConeRows:
        """Anitescu's relaxed friction cone per point, polyhedral form.

        Rows ``2i, 2i+1``: ``phi_i/h + Jn_i v + mu Jt_i v >= 0`` and
        ``phi_i/h + Jn_i v - mu Jt_i v >= 0``, i.e. ``(phi/h + Jn v, mu Jt v) in SOC(2)``.
        """
        G = np.empty((2 * self.n_points, geometry.Jn.shape[1]))
        G[0::2] = geometry.Jn + mu * geometry.Jt
        G[1::2] = geometry.Jn - mu * geometry.Jt
        g = np.repeat(geometry.phi / h, 2)
        if geometry.dJn is None:
            return ConeRows(G, g, None, None, [("nonneg", 2 * self.n_points)])
        dG = np.empty((2 * self.n_points,) + geometry.dJn.shape[1:])
        dG[0::2] = geometry.dJn + mu * geometry.dJt
        dG[1::2] = geometry.dJn - mu * geometry.dJt
        dg = np.repeat(geometry.dphi / h, 2, axis=0)
        return ConeRows(G, g, dG, dg, [("nonneg", 2 * self.n_points)])

    def forces_from_duals(self, z: np.ndarray, h: float, mu: float) -> np.ndarray:
        """(N, 2) normal and tangential contact force [N] from the duals of the rows."""
        lam = z.reshape(self.n_points, 2)
        return np.column_stack([(lam[:, 0] + lam[:, 1]) / h, mu * (lam[:, 0] - lam[:, 1]) / h])

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_points={self.n_points}, width={self.width})"


def positive(table: Mapping[str, Any], key: str, default: float, allow_zero: bool = False) -> float:
    """Read a finite number > 0 (or >= 0) from a config table, with a ConfigError otherwise."""
    value = table.get(key, default)
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"contact_model.{key}", f"must be a number, got {value!r}") from None
    ok = np.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(f"contact_model.{key}", f"must be finite and {bound}, got {value}")
    return value
