r"""What a contact model contributes to one time step's cone program.

A contact model owns the pusher points: how many there are, where they sit on the pad,
how their masses are split, what couples them (springs, dampers) and the contact cone of
each point against the object. It returns program pieces and their derivatives; it never
solves anything and knows neither the task nor the solver.

Every piece is given in *local coordinates*, the way finite elements are: an entry of a
piece depends on a handful of generalized coordinates, listed by index in ``cols``. That
keeps each step's data and its derivatives linear in the number of points N (each spring
touches 4 coordinates, each contact row the object's coordinates and one point's 2)
instead of the cube of N of dense tensors. ``dense()`` helpers expand them for tests.

The pieces, for generalized coordinates ``q`` (velocity ``v`` has the same layout):

- geometry (from the task): for each point ``i``, signed distance ``phi_i`` and the normal
  and tangential velocity rows ``J_n,i v``, ``J_t,i v`` over the coordinates ``cols[i]``;
- contact cones (:meth:`ContactModel.contact_cones`): rows ``g_r + G_r v`` in a product of
  cones, built from the geometry. The default is Anitescu's planar cone
  ``(phi/h + J_n v, mu J_t v) in SOC(2)``, emitted in its exact polyhedral form
  ``phi/h + J_n v +- mu J_t v >= 0`` (two orthant rows, so QP solvers take it too) with
  duals ``l+, l-``: normal impulse ``l+ + l-``, tangential impulse ``mu (l+ - l-)``. A
  model may emit second-order-cone rows instead (``cone_form = "soc"``): the kinds in
  ``ConeRows.cones`` are what the program gets;
- coupling (:meth:`ContactModel.coupling`): a quadratic term ``1/2 v_p' H_c v_p`` and a
  force ``f_c`` on the pusher velocities ``v_p`` (2N), one block per link.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from bilevel.errors import ConfigError
from bilevel.parameters import Parameter, PieceDerivatives


@dataclass
class PointGeometry:
    """The object's contact geometry at each pusher point, in local coordinates.

    Point ``i`` depends on the generalized coordinates ``cols[i]`` (k of them: the object's
    configuration, then the point's x and y). Derivatives are with respect to the same
    coordinates: ``dJn[i, a, b] = d Jn[i, a] / d q[cols[i, b]]``.
    """

    phi: np.ndarray  # (N,) signed distance of each point's surface [m]
    cols: np.ndarray  # (N, k) int: coordinates of point i
    Jn: np.ndarray  # (N, k) normal velocity row
    Jt: np.ndarray  # (N, k) tangential velocity row
    dphi: np.ndarray | None  # (N, k); None when derivatives were not asked for
    dJn: np.ndarray | None  # (N, k, k)
    dJt: np.ndarray | None  # (N, k, k)

    @property
    def n_points(self) -> int:
        return int(self.phi.shape[0])

    def dense_rows(self, nv: int) -> tuple[np.ndarray, np.ndarray]:
        """``(Jn, Jt)`` as dense (N, nv) matrices."""
        return _scatter_rows(self.cols, self.Jn, nv), _scatter_rows(self.cols, self.Jt, nv)

    def dense_dphi(self, nq: int) -> np.ndarray:
        """``d phi / d q`` as a dense (N, nq) matrix."""
        return _scatter_rows(self.cols, self.dphi, nq)


@dataclass
class ConeRows:
    """Rows ``g + G v`` in the product of ``cones``, in local coordinates.

    Row ``r`` depends on the coordinates ``cols[r]``: ``G[r, a]`` multiplies ``v[cols[r, a]]``
    and ``dG[r, a, b] = d G[r, a] / d q[cols[r, b]]``, ``dg[r, b] = d g[r] / d q[cols[r, b]]``.
    ``point[r]`` is the pusher point the row belongs to.
    """

    cols: np.ndarray  # (r, k) int
    G: np.ndarray  # (r, k)
    g: np.ndarray  # (r,)
    dG: np.ndarray | None  # (r, k, k); None when the geometry carries no derivatives
    dg: np.ndarray | None  # (r, k)
    cones: list[tuple[str, int]]
    point: np.ndarray  # (r,) int

    @property
    def n_rows(self) -> int:
        return int(self.g.shape[0])

    def dense(self, nv: int) -> np.ndarray:
        """``G`` as a dense (r, nv) matrix."""
        return _scatter_rows(self.cols, self.G, nv)


@dataclass
class Coupling:
    """Quadratic coupling on the pusher velocities ``v_p`` (2N), one block per link.

    Link ``e`` acts on ``v_p[cols[e]]``: ``1/2 v' H[e] v - f[e]' v`` with
    ``dH[e, a, b, c] = d H[e, a, b] / d p[cols[e, c]]`` and ``df[e, a, c] = d f[e, a] /
    d p[cols[e, c]]`` (``p`` the pusher positions, flattened like ``v_p``).
    """

    cols: np.ndarray  # (E, k) int, indices into the 2N pusher coordinates
    H: np.ndarray  # (E, k, k)
    f: np.ndarray  # (E, k) force [N]
    dH: np.ndarray | None  # (E, k, k, k); None if not asked for
    df: np.ndarray | None  # (E, k, k)

    @property
    def n_links(self) -> int:
        return int(self.cols.shape[0])

    def dense(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """``(H, f)`` summed over the links as a dense (n, n) matrix and (n,) vector."""
        H = np.zeros((n, n))
        f = np.zeros(n)
        for e in range(self.n_links):
            c = self.cols[e]
            H[np.ix_(c, c)] += self.H[e]
            np.add.at(f, c, self.f[e])
        return H, f


def _scatter_rows(cols: np.ndarray, local: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((cols.shape[0], n))
    np.add.at(out, (np.arange(cols.shape[0])[:, None], cols), local)
    return out


def no_coupling(n_points: int, derivatives: bool) -> Coupling:
    """The empty coupling (independent points)."""
    cols = np.zeros((0, 4), dtype=np.intp)
    H, f = np.zeros((0, 4, 4)), np.zeros((0, 4))
    if not derivatives:
        return Coupling(cols, H, f, None, None)
    return Coupling(cols, H, f, np.zeros((0, 4, 4, 4)), np.zeros((0, 4, 4)))


class ContactModel:
    """Base class of contact models; subclasses set ``name`` and override what differs.

    Subclasses list the config keys they read in ``parameters`` (keys of the
    ``[contact_model]`` table) and build themselves in :meth:`from_config`. ``cone_form``
    declares the form of the contact cones a model emits: ``"polyhedral"`` (orthant rows,
    every backend) or ``"soc"`` (second-order-cone rows, conic backends only).
    """

    name: ClassVar[str] = ""
    parameters: ClassVar[tuple[str, ...]] = ()
    cone_form: ClassVar[str] = "polyhedral"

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
        return no_coupling(self.n_points, derivatives)

    def contact_cones(self, geometry: PointGeometry, h: float, mu: float) -> ConeRows:
        """Anitescu's relaxed friction cone per point, polyhedral form.

        Rows ``2i, 2i+1``: ``phi_i/h + Jn_i v + mu Jt_i v >= 0`` and
        ``phi_i/h + Jn_i v - mu Jt_i v >= 0``, i.e. ``(phi/h + Jn v, mu Jt v) in SOC(2)``.
        """
        return anitescu_rows(geometry, h, mu)

    def coulomb_shift(self, geometry: PointGeometry, v: np.ndarray, mu: float,
                      derivatives: bool = False) -> CoulombShift:
        r"""The shift of the contact rows that turns Anitescu's cone into Coulomb's law.

        Anitescu's rows ``phi/h + J_n v +- mu J_t v >= 0`` let a sliding point separate at
        ``mu |J_t v|`` while it delivers a normal impulse. Shifting both rows of point
        ``i`` by ``c_i = mu |J_t,i v*|``, with ``v*`` the solution of the shifted program
        (a fixed point, Tasora & Anitescu), leaves ``phi/h + J_n v >= 0`` complementary to
        the normal impulse, i.e. Signorini's condition with Coulomb friction. This is the
        shift for the polyhedral rows of :func:`anitescu_rows`; a model with other rows
        overrides it.
        """
        if self.cone_form != "polyhedral":
            raise NotImplementedError(f"{type(self).__name__} emits {self.cone_form!r} rows "
                                      "and defines no Coulomb correction")
        return anitescu_coulomb_shift(geometry, v, mu, derivatives)

    def forces_from_duals(self, z: np.ndarray, h: float, mu: float) -> np.ndarray:
        """(N, 2) normal and tangential contact force [N] from the duals of the rows."""
        lam = z.reshape(self.n_points, 2)
        return np.column_stack([(lam[:, 0] + lam[:, 1]) / h, mu * (lam[:, 0] - lam[:, 1]) / h])

    # -- differentiable parameters (identification, see bilevel.parameters) ---------------
    #: the model's parameters the step depends on smoothly (keys of ``[contact_model]``);
    #: a model declaring one supplies its derivative in :meth:`piece_derivatives`
    differentiable: ClassVar[tuple[Parameter, ...]] = ()

    def config(self) -> dict[str, Any]:
        """The model's ``[contact_model]`` keys (``parameters``) and their values."""
        return {key: getattr(self, key) for key in self.parameters}

    def parameter_values(self) -> dict[str, float]:
        """Current values of the ``differentiable`` parameters."""
        return {p.name: float(getattr(self, p.name)) for p in self.differentiable}

    def with_parameters(self, values: Mapping[str, float]) -> ContactModel:
        """A copy with the given ``differentiable`` parameters changed (rebuilt from config)."""
        self._check_differentiable(values)
        return type(self).from_config({**self.config(),
                                       **{k: float(v) for k, v in values.items()}})

    def _check_differentiable(self, names: Any) -> None:
        declared = {p.name for p in self.differentiable}
        unknown = [n for n in names if n not in declared]
        if unknown:
            raise ConfigError(f"contact_model.{unknown[0]}", "not a differentiable parameter "
                              f"of {self.name!r}; declared: "
                              f"{', '.join(sorted(declared)) or 'none'}")

    def piece_derivatives(self, geometry: PointGeometry, points: np.ndarray, h: float,
                          mu: float, names: Sequence[str]) -> PieceDerivatives:
        r"""Derivatives of :meth:`coupling` and :meth:`contact_cones` with respect to the
        model's own parameters ``names`` (each one of ``differentiable``).

        ``points`` (N, 2) are the pusher positions, ``geometry`` the contact geometry at
        them, ``mu`` the pusher friction the task passes to :meth:`contact_cones`. A model
        without differentiable parameters has nothing to differentiate.
        """
        self._check_differentiable(names)
        raise NotImplementedError(f"{type(self).__name__} declares "
                                  f"{[p.name for p in self.differentiable]} but does not "
                                  "implement piece_derivatives")

    def cone_mu_derivative(self, geometry: PointGeometry, h: float, mu: float
                           ) -> tuple[np.ndarray, np.ndarray]:
        """``(dG/dmu (r, k), dg/dmu (r,))`` of :meth:`contact_cones` (the task's ``mu_pusher``).

        The default is that of Anitescu's rows, ``dG = +-Jt``, ``dg = 0``; a model that
        overrides :meth:`contact_cones` must override this too before ``mu_pusher`` can be
        identified with it.
        """
        if type(self).contact_cones is not ContactModel.contact_cones:
            raise NotImplementedError(
                f"{type(self).__name__} overrides contact_cones but not cone_mu_derivative: "
                "its rows' derivative with respect to the pusher friction is unknown")
        dG = np.empty((2 * geometry.n_points, geometry.Jt.shape[1]))
        dG[0::2] = geometry.Jt
        dG[1::2] = -geometry.Jt
        return dG, np.zeros(2 * geometry.n_points)

    def cone_gap_derivative(self, geometry: PointGeometry, h: float, mu: float) -> np.ndarray:
        """``d g_r / d phi_i`` (r,) of :meth:`contact_cones`, ``i`` the point of row ``r``.

        For a geometry parameter that shifts every signed distance (the pusher radius: ``phi
        = sd - r_p``, rows ``G`` unchanged). Default: Anitescu's ``g = phi / h``; a model that
        overrides :meth:`contact_cones` must override this too.
        """
        if type(self).contact_cones is not ContactModel.contact_cones:
            raise NotImplementedError(
                f"{type(self).__name__} overrides contact_cones but not cone_gap_derivative")
        return np.full(2 * geometry.n_points, 1.0 / h)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_points={self.n_points}, width={self.width})"


def anitescu_rows(geometry: PointGeometry, h: float, mu: float) -> ConeRows:
    """Rows ``phi_i/h + (Jn_i +- mu Jt_i) v >= 0`` (two per point), with derivatives."""
    N = geometry.n_points
    G = np.empty((2 * N, geometry.Jn.shape[1]))
    G[0::2] = geometry.Jn + mu * geometry.Jt
    G[1::2] = geometry.Jn - mu * geometry.Jt
    g = np.repeat(geometry.phi / h, 2)
    cols = np.repeat(geometry.cols, 2, axis=0)
    point = np.repeat(np.arange(N), 2)
    cones = [("nonneg", 2 * N)]
    if geometry.dJn is None:
        return ConeRows(cols, G, g, None, None, cones, point)
    dG = np.empty((2 * N,) + geometry.dJn.shape[1:])
    dG[0::2] = geometry.dJn + mu * geometry.dJt
    dG[1::2] = geometry.dJn - mu * geometry.dJt
    dg = np.repeat(geometry.dphi / h, 2, axis=0)
    return ConeRows(cols, G, g, dG, dg, cones, point)


#: Below this tangential speed [m/s] a point sticks, for the Coulomb correction's derivative
#: (sliding points move at 1e-5 m/s and more; a sticking one at rounding, ~1e-20).
STICK_SPEED = 1e-12


@dataclass
class CoulombShift:
    """Per contact row: ``shift`` (r,) added to ``g``, in local coordinates ``cols`` (r, k)
    its derivatives ``d_velocity[r, a] = d shift_r / d v[cols[r, a]]`` and ``d_config[r, b]
    = d shift_r / d q[cols[r, b]]`` (None when not asked for; ``d_config`` also when the
    geometry carries no derivatives)."""

    shift: np.ndarray
    cols: np.ndarray
    d_velocity: np.ndarray | None
    d_config: np.ndarray | None


def anitescu_coulomb_shift(geometry: PointGeometry, v: np.ndarray, mu: float,
                           derivatives: bool) -> CoulombShift:
    """``c = mu |J_t v|`` on both rows of each point (see :meth:`ContactModel.coulomb_shift`)."""
    local_v = v[geometry.cols]  # (N, k)
    w_t = np.einsum("ik,ik->i", geometry.Jt, local_v)
    shift = np.repeat(mu * np.abs(w_t), 2)
    cols = np.repeat(geometry.cols, 2, axis=0)
    if not derivatives:
        return CoulombShift(shift, cols, None, None)
    # at stick (J_t v = 0 to rounding) |.| has a kink: take the subgradient 0, the mean of
    # the one-sided derivatives, so that the answer does not depend on the last bit of v
    sign = np.where(np.abs(w_t) > STICK_SPEED, np.sign(w_t), 0.0)[:, None]
    d_velocity = np.repeat(mu * sign * geometry.Jt, 2, axis=0)
    if geometry.dJt is None:  # the geometry was computed without derivatives
        return CoulombShift(shift, cols, d_velocity, None)
    d_config = np.repeat(mu * sign * np.einsum("iab,ia->ib", geometry.dJt, local_v), 2, axis=0)
    return CoulombShift(shift, cols, d_velocity, d_config)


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
