"""Trajectory costs for the upper level: quadratic tracking, SDF penalty, sums.

Every cost implements the :class:`bilevel.optimizers.base.Cost` protocol: values of the
stage cost ``l(x_t, u_t, t)`` (``t = 0..T-1``) and of the terminal cost ``l_T(x_T)``, their
gradients and their Gauss-Newton Hessians.

Convention (the paper's, eq. (6)): quadratic terms are written **without** a factor 1/2,

.. math::

    J = (x_T - x_g)^\\top Q_T (x_T - x_g)
        + \\sum_{t=0}^{T-1} \\Big[ (x_t - x^{ref}_t)^\\top Q (x_t - x^{ref}_t)
        + (u_t - u^{ref})^\\top R (u_t - u^{ref})
        + \\tfrac12 w \\sum_i \\phi_i(x_t)^2 \\Big],

so the Hessian of the quadratic terms is ``2 Q`` / ``2 R`` / ``2 Q_T``, while the SDF penalty
keeps the paper's 1/2 (Hessian ``w J' J``). The paper sums ``t = 1..T-1`` with controls
``u_1..u_{T-1}``; here the horizon is indexed ``u_0..u_{T-1}``, ``x_0..x_T`` (the same
problem shifted by one). The ``t = 0`` state terms are constants (``x_0`` is fixed).

Batched evaluation (optional, for the optimizer's hot loop): ``stage_derivatives_batch(xs,
us, start=0)`` takes the stage states ``xs`` (T, nx) and controls ``us`` (T, nu) of
``t = start..start+T-1`` and returns a :class:`~bilevel.optimizers.base.StageDerivatives`
whose fields carry a leading time axis (``lx`` (T, nx), ``lu`` (T, nu), ``lxx``
(T, nx, nx), ``luu`` (T, nu, nu), ``lux`` (T, nu, nx)); ``stage_batch(xs, us, start=0)``
returns the (T,) values. The costs here implement both with the arithmetic of the per-step
methods; a cost without them (a third party's) is evaluated step by step
(:func:`stage_derivatives_batch`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from bilevel.errors import InvalidInputError
from bilevel.optimizers.base import Cost, StageDerivatives, stage_batch, stage_derivatives_batch

__all__ = [
    "QuadraticCost",
    "SignedDistancePenalty",
    "SumCost",
    "box_rotation_cost",
    "stage_batch",
    "stage_derivatives_batch",
    "yaw_ramp_reference",
]


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _finite_array(value, name: str, ndim: int | tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(name, f"must be a numeric array ({exc})") from None
    ndims = (ndim,) if isinstance(ndim, int) else ndim
    if a.ndim not in ndims:
        raise InvalidInputError(name, f"must have {' or '.join(map(str, ndims))} dimensions, "
                                      f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(name, "must be finite")
    return a


def _weight_matrix(value, name: str, n: int | None) -> np.ndarray:
    """A symmetric positive semidefinite (n, n) matrix; a 1-D input is its diagonal."""
    a = _finite_array(value, name, (1, 2))
    if a.ndim == 1:
        a = np.diag(a)
    if a.shape[0] != a.shape[1] or (n is not None and a.shape[0] != n):
        want = f"({n}, {n})" if n is not None else "square"
        raise InvalidInputError(name, f"must be {want}, got shape {a.shape}")
    scale = max(1.0, float(np.max(np.abs(a)))) if a.size else 1.0
    if not np.allclose(a, a.T, rtol=0.0, atol=1e-12 * scale):
        raise InvalidInputError(name, "must be symmetric")
    a = 0.5 * (a + a.T)
    if a.size and float(np.min(np.linalg.eigvalsh(a))) < -1e-12 * scale:
        raise InvalidInputError(name, "must be positive semidefinite")
    return a


class QuadraticCost:
    """Quadratic tracking cost in the paper's convention (no 1/2).

    .. math::

        l(x, u, t) = (x - x^{ref}_t)^\\top Q (x - x^{ref}_t)
                     + (u - u^{ref}_t)^\\top R (u - u^{ref}_t),
        \\qquad l_T(x) = (x - x_g)^\\top Q_T (x - x_g).

    Parameters
    ----------
    Q, Q_T : array_like, (nx, nx) or (nx,)
        Stage and terminal state weights (symmetric PSD; a vector is a diagonal).
    R : array_like, (nu, nu) or (nu,)
        Control weight (symmetric PSD; a vector is a diagonal).
    x_goal : array_like, (nx,)
        Terminal target ``x_g``; also the stage reference when ``x_ref`` is None.
    u_ref : array_like, (nu,) or (T, nu), optional
        Control reference (default 0).
    x_ref : array_like, (T, nx) or (T+1, nx), optional
        Stage state reference ``x^ref_t`` indexed by the stage ``t`` (row T, if given, is
        ignored: the terminal cost tracks ``x_goal``). Default: ``x_goal`` at every stage.

    Derivatives: ``lx = 2 Q (x - x_ref_t)``, ``lu = 2 R (u - u_ref_t)``, ``lxx = 2 Q``,
    ``luu = 2 R``, ``lux = 0`` (exact; Gauss-Newton is exact for a quadratic).
    """

    def __init__(self, Q, R, Q_T, x_goal, u_ref=None, x_ref=None):
        self.x_goal = _readonly(_finite_array(x_goal, "x_goal", 1))
        nx = self.x_goal.size
        self.Q = _readonly(_weight_matrix(Q, "Q", nx))
        self.Q_T = _readonly(_weight_matrix(Q_T, "Q_T", nx))
        self.R = _readonly(_weight_matrix(R, "R", None))
        self.nx, self.nu = nx, self.R.shape[0]
        if u_ref is None:
            self.u_ref = None
        else:
            ur = _finite_array(u_ref, "u_ref", (1, 2))
            if ur.shape[-1] != self.nu:
                raise InvalidInputError("u_ref", f"last dimension must be nu={self.nu}, "
                                                 f"got shape {ur.shape}")
            self.u_ref = _readonly(ur)
        if x_ref is None:
            self.x_ref = None
        else:
            xr = _finite_array(x_ref, "x_ref", 2)
            if xr.shape[1] != nx or xr.shape[0] < 1:
                raise InvalidInputError("x_ref", f"must be (T, {nx}), got shape {xr.shape}")
            self.x_ref = _readonly(xr)
        self._2Q, self._2R, self._2QT = (_readonly(2.0 * m) for m in (self.Q, self.R, self.Q_T))
        # the weights are checked positive semidefinite: every value is >= 0, which lets the
        # optimizer stop a line-search rollout early once its partial cost is too high
        self.nonnegative = True
        self._lux = _readonly(np.zeros((self.nu, nx)))

    def _xr(self, t: int) -> np.ndarray:
        if self.x_ref is None:
            return self.x_goal
        if not 0 <= t < self.x_ref.shape[0]:
            raise InvalidInputError(
                "x_ref", f"has {self.x_ref.shape[0]} rows but stage t={t} was requested"
            )
        return self.x_ref[t]

    def _ur(self, t: int) -> np.ndarray | None:
        if self.u_ref is None or self.u_ref.ndim == 1:
            return self.u_ref
        if not 0 <= t < self.u_ref.shape[0]:
            raise InvalidInputError(
                "u_ref", f"has {self.u_ref.shape[0]} rows but stage t={t} was requested"
            )
        return self.u_ref[t]

    def _du(self, u, t):
        ur = self._ur(t)
        u = np.asarray(u, dtype=float)
        return u if ur is None else u - ur

    def stage(self, x, u, t):
        # the same products as stage_derivatives' (x, u are float arrays on the hot path)
        dx = (x if type(x) is np.ndarray else np.asarray(x, dtype=float)) - (
            self.x_goal if self.x_ref is None else self._xr(t))
        du = (u if type(u) is np.ndarray and self.u_ref is None else self._du(u, t))
        return float(dx @ self.Q @ dx + du @ self.R @ du)

    def stage_derivatives(self, x, u, t):
        dx = np.asarray(x, dtype=float) - self._xr(t)
        du = self._du(u, t)
        return StageDerivatives(
            lx=self._2Q @ dx, lu=self._2R @ du, lxx=self._2Q, luu=self._2R, lux=self._lux
        )

    def _refs(self, T: int, start: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
        """``x_ref_t`` (T, nx) or (nx,) and ``u_ref_t`` (T, nu), (nu,) or None, for
        ``t = start..start+T-1``."""
        end = start + T
        xr = self.x_goal
        if self.x_ref is not None:
            if self.x_ref.shape[0] < end:
                raise InvalidInputError(
                    "x_ref", f"has {self.x_ref.shape[0]} rows but stage t={end - 1} was "
                             "requested"
                )
            xr = self.x_ref[start:end]
        ur = self.u_ref
        if ur is not None and ur.ndim == 2:
            if ur.shape[0] < end:
                raise InvalidInputError(
                    "u_ref", f"has {ur.shape[0]} rows but stage t={end - 1} was requested"
                )
            ur = ur[start:end]
        return xr, ur

    def stage_batch(self, xs, us, start=0):
        """(T,) stage values at ``xs`` (T, nx), ``us`` (T, nu) of ``t = start..``."""
        xr, ur = self._refs(us.shape[0], start)
        dx = xs - xr
        du = us if ur is None else us - ur
        return np.einsum("ti,ti->t", dx @ self.Q, dx) + np.einsum("ti,ti->t", du @ self.R, du)

    def stage_derivatives_batch(self, xs, us, start=0):
        """Stacked :meth:`stage_derivatives` (module docstring)."""
        T = us.shape[0]
        xr, ur = self._refs(T, start)
        dx = xs - xr
        du = us if ur is None else us - ur
        return StageDerivatives(
            lx=dx @ self._2Q.T, lu=du @ self._2R.T,
            lxx=np.broadcast_to(self._2Q, (T, self.nx, self.nx)),
            luu=np.broadcast_to(self._2R, (T, self.nu, self.nu)),
            lux=np.broadcast_to(self._lux, (T, self.nu, self.nx)),
        )

    def terminal(self, x):
        dx = np.asarray(x, dtype=float) - self.x_goal
        return float(dx @ self.Q_T @ dx)

    def terminal_derivatives(self, x):
        dx = np.asarray(x, dtype=float) - self.x_goal
        return self._2QT @ dx, self._2QT


class SignedDistancePenalty:
    """The paper's SDF penalty ``1/2 w sum_i phi_i(x)^2`` (stage cost, no control term).

    Parameters
    ----------
    phi : callable
        ``phi(x) -> (N,)`` signed distances of the N pusher points.
    phi_jacobian : callable
        ``phi_jacobian(x) -> (N, nx)``, the Jacobian of ``phi``.
    weight : float
        ``w >= 0``.
    terminal : bool, default False
        Also apply the penalty to ``x_T`` (the paper applies it to stages only).

    Derivatives: ``lx = w J' phi``; Gauss-Newton Hessian ``lxx = w J' J`` (the term
    ``w sum_i phi_i d^2 phi_i`` is dropped); ``lu``, ``luu``, ``lux`` are zero. The
    penalty is two-sided, as printed: it pulls penetrating points out as well as separated
    points in (the lower level already keeps ``phi`` near or above 0).
    """

    def __init__(
        self,
        phi: Callable[[np.ndarray], np.ndarray],
        phi_jacobian: Callable[[np.ndarray], np.ndarray],
        weight: float,
        *,
        terminal: bool = False,
    ):
        if not callable(phi):
            raise InvalidInputError("phi", "must be callable phi(x) -> (N,)")
        if not callable(phi_jacobian):
            raise InvalidInputError("phi_jacobian", "must be callable phi_jacobian(x) -> (N, nx)")
        try:
            w = float(weight)
        except (TypeError, ValueError):
            raise InvalidInputError("weight", f"must be a number, got {weight!r}") from None
        if not np.isfinite(w) or w < 0:
            raise InvalidInputError("weight", f"must be finite and >= 0, got {weight!r}")
        self.phi, self.phi_jacobian, self.weight = phi, phi_jacobian, w
        self.apply_terminal = bool(terminal)
        self.nonnegative = True  # 1/2 w phi^2 with w >= 0

    def _eval(self, x):
        x = np.asarray(x, dtype=float)
        d = self.phi(x)
        if type(d) is not np.ndarray or d.dtype != np.float64 or d.ndim != 1:
            d = np.atleast_1d(np.asarray(d, dtype=float))
        if d.ndim != 1:
            raise InvalidInputError("phi", f"must return shape (N,), got {d.shape}")
        return x, d

    def _jac(self, x, n):
        J = np.asarray(self.phi_jacobian(x), dtype=float)
        if J.ndim == 1 and n == 1:
            J = J.reshape(1, -1)
        if J.shape != (n, x.size):
            raise InvalidInputError("phi_jacobian", f"must return ({n}, {x.size}), got {J.shape}")
        return J

    def _value(self, x):
        _, d = self._eval(x)
        return 0.5 * self.weight * float(d @ d)

    def _derivs(self, x):
        x, d = self._eval(x)
        J = self._jac(x, d.size)
        return self.weight * (J.T @ d), self.weight * (J.T @ J)

    def stage(self, x, u, t):
        return self._value(x)

    def stage_derivatives(self, x, u, t):
        lx, lxx = self._derivs(x)
        nu = np.asarray(u).size
        return StageDerivatives(
            lx=lx, lu=np.zeros(nu), lxx=lxx, luu=np.zeros((nu, nu)), lux=np.zeros((nu, lx.size))
        )

    def stage_batch(self, xs, us, start=0):
        """(T,) stage values at ``xs`` (T, nx) (the penalty does not depend on ``t``)."""
        return np.array([self._value(x) for x in xs])

    def stage_derivatives_batch(self, xs, us, start=0):
        """Stacked :meth:`stage_derivatives`: ``phi`` and its Jacobian per state, then the
        products for all steps at once."""
        T, nx = xs.shape
        nu = us.shape[1]
        phis, Js = [], []
        for x in xs:
            x, d = self._eval(x)
            phis.append(d)
            Js.append(self._jac(x, d.size))
        phi, J = np.stack(phis), np.stack(Js)  # (T, N), (T, N, nx)
        Jt = np.swapaxes(J, 1, 2)  # stacked matmul: the per-step products, bit for bit
        return StageDerivatives(
            lx=self.weight * (Jt @ phi[:, :, None])[:, :, 0],
            lu=np.zeros((T, nu)),
            lxx=self.weight * (Jt @ J),
            luu=np.zeros((T, nu, nu)), lux=np.zeros((T, nu, nx)),
        )

    def terminal(self, x):
        return self._value(x) if self.apply_terminal else 0.0

    def terminal_derivatives(self, x):
        if self.apply_terminal:
            return self._derivs(x)
        n = np.asarray(x).size
        return np.zeros(n), np.zeros((n, n))


_DERIV_FIELDS = ("lx", "lu", "lxx", "luu", "lux")


class SumCost:
    """The sum of costs: values, gradients and Gauss-Newton Hessians add.

    ``nonnegative`` (every stage and terminal value >= 0) holds when it holds for all parts.
    """

    def __init__(self, *costs: Cost):
        if not costs:
            raise InvalidInputError("costs", "SumCost needs at least one cost")
        for i, c in enumerate(costs):
            if not isinstance(c, Cost):
                raise InvalidInputError(
                    f"costs[{i}]", f"{type(c).__name__} does not implement the Cost protocol"
                )
        self.costs: tuple[Cost, ...] = tuple(costs)
        self.nonnegative = all(getattr(c, "nonnegative", False) for c in self.costs)

    def stage(self, x, u, t):
        total = 0.0  # the parts in order, as sum() would add them (a loop is faster)
        for c in self.costs:
            total += c.stage(x, u, t)
        return float(total)

    def stage_derivatives(self, x, u, t):
        ds = [c.stage_derivatives(x, u, t) for c in self.costs]
        tot = {k: np.array(getattr(ds[0], k), dtype=float) for k in _DERIV_FIELDS}
        for d in ds[1:]:
            for k in _DERIV_FIELDS:
                tot[k] = tot[k] + getattr(d, k)
        return StageDerivatives(**tot)

    def stage_batch(self, xs, us, start=0):
        """(T,) stage values: the parts' batches summed (per step for a part without one)."""
        total = np.array(stage_batch(self.costs[0], xs, us, start), dtype=float)
        for c in self.costs[1:]:
            total = total + stage_batch(c, xs, us, start)
        return total

    def stage_derivatives_batch(self, xs, us, start=0):
        """Stacked derivatives: the parts' batches summed in order."""
        ds = [stage_derivatives_batch(c, xs, us, start) for c in self.costs]
        tot = {k: np.array(getattr(ds[0], k), dtype=float) for k in _DERIV_FIELDS}
        for d in ds[1:]:
            for k in _DERIV_FIELDS:
                tot[k] = tot[k] + getattr(d, k)
        return StageDerivatives(**tot)

    def terminal(self, x):
        total = 0.0
        for c in self.costs:
            total += c.terminal(x)
        return float(total)

    def terminal_derivatives(self, x):
        ds = [c.terminal_derivatives(x) for c in self.costs]
        lx = np.array(ds[0][0], dtype=float)
        lxx = np.array(ds[0][1], dtype=float)
        for gx, hxx in ds[1:]:
            lx = lx + gx
            lxx = lxx + hxx
        return lx, lxx


def yaw_ramp_reference(
    x_goal, x0, T: int, yaw_index: int = 0, ramp_steps: int | None = None
) -> np.ndarray:
    """A smooth yaw reference for :class:`QuadraticCost` ``x_ref`` (an option beside the paper).

    Row ``t`` (``t = 0..T-1``) equals ``x_goal`` except entry ``yaw_index``, which follows
    the smoothstep ramp

    .. math:: \\psi_t = \\psi_0 + (\\psi_g - \\psi_0)\\,(3 s^2 - 2 s^3),\\quad
              s = \\min(t / n_{ramp}, 1),

    from ``x0[yaw_index]`` at ``t = 0`` to the goal at ``t = ramp_steps`` (default ``T``,
    i.e. the terminal state) and constant afterwards. Zero slope at both ends.

    Returns
    -------
    ndarray, (T, nx)
    """
    xg = _finite_array(x_goal, "x_goal", 1)
    xs = _finite_array(x0, "x0", 1)
    if xs.shape != xg.shape:
        raise InvalidInputError("x0", f"must have the shape of x_goal {xg.shape}, got {xs.shape}")
    if isinstance(T, bool) or not isinstance(T, (int, np.integer)) or T < 1:
        raise InvalidInputError("T", f"must be an integer >= 1, got {T!r}")
    if not isinstance(yaw_index, (int, np.integer)) or not -xg.size <= yaw_index < xg.size:
        raise InvalidInputError("yaw_index", f"must index a state of size {xg.size}")
    n = T if ramp_steps is None else ramp_steps
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InvalidInputError("ramp_steps", f"must be an integer >= 1, got {ramp_steps!r}")
    s = np.minimum(np.arange(T) / n, 1.0)
    ref = np.tile(xg, (T, 1))
    ref[:, yaw_index] = xs[yaw_index] + (xg[yaw_index] - xs[yaw_index]) * (3 * s**2 - 2 * s**3)
    return ref


def box_rotation_cost(
    dynamics,
    goal_yaw_rad: float,
    *,
    horizon: int,
    state_yaw_weight: float = 1.0,
    state_pusher_weight: float = 0.1,
    terminal_yaw_weight: float = 1e4,
    terminal_pusher_weight: float = 1.0,
    control_weight: float = 1e-4,
    sdf_weight: float = 1e5,
    yaw_reference: bool = False,
) -> SumCost:
    """The box-rotation cost of eq. (6): quadratic tracking plus the SDF penalty.

    ``x_goal = dynamics.x0`` with the yaw (index 0) replaced by ``goal_yaw_rad``: the pusher
    points are pulled back to their initial positions (and, in ``dynamic`` mode, the
    velocities to their initial values, with the pusher weights).

    Weights (defaults are the design prototype's, which reached 10-40 degrees with both
    contact models)::

        Q   = diag(state_yaw_weight, state_pusher_weight, ...)       default diag(1, 0.1, ...)
        Q_T = diag(terminal_yaw_weight, terminal_pusher_weight, ...)  default diag(1e4, 1, ...)
        R   = control_weight * I_nu                                  default 1e-4 I
        w   = sdf_weight                                             default 1e5

    What the paper prints (Sec. IV): Q = diag(1, 0.1, 0.1) (point) and
    diag(1, 0.1, 0.1, 0.1, 0.1) (FDLC) -- our default Q; R "= diag(1, 0.1, 0.1)" (point,
    3x3) and a 5x5 diag(1, 0.1, ...) (FDLC), although u has 2 and 4 entries, so R cannot
    be used as printed (and R ~ 1 against forces of 10-30 N and errors of ~0.3 rad would
    make the optimum "do nothing"); no terminal weight (eq. (6) reuses Q at x_T) and no
    SDF weight w are given. The paper's convention (x'Qx, no 1/2) is kept.

    Parameters
    ----------
    dynamics
        Uses only ``nx``, ``nu``, ``x0``, ``layout`` (optional: ``layout.yaw`` is the yaw's
        index, 0 without a layout), ``signed_distance(x) -> (n_points,)`` and
        ``signed_distance_jacobian(x) -> (n_points, nx)``.
    goal_yaw_rad : float
        Goal yaw (absolute, radians).
    horizon : int
        T; used for the yaw reference.
    yaw_reference : bool
        If True the stage yaw tracks :func:`yaw_ramp_reference` instead of the goal.
    """
    nx, nu = int(dynamics.nx), int(dynamics.nu)
    x0 = _finite_array(dynamics.x0, "dynamics.x0", 1)
    if x0.size != nx:
        raise InvalidInputError("dynamics.x0", f"must have nx={nx} entries, got {x0.size}")
    try:
        goal = float(goal_yaw_rad)
    except (TypeError, ValueError):
        raise InvalidInputError("goal_yaw_rad", f"must be a number, got {goal_yaw_rad!r}") from None
    if not np.isfinite(goal):
        raise InvalidInputError("goal_yaw_rad", "must be finite")
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise InvalidInputError("horizon", f"must be an integer >= 1, got {horizon!r}")
    for name, value in [
        ("state_yaw_weight", state_yaw_weight),
        ("state_pusher_weight", state_pusher_weight),
        ("terminal_yaw_weight", terminal_yaw_weight),
        ("terminal_pusher_weight", terminal_pusher_weight),
        ("control_weight", control_weight),
        ("sdf_weight", sdf_weight),
    ]:
        if not isinstance(value, (int, float, np.floating, np.integer)) or isinstance(value, bool) \
                or not np.isfinite(value) or value < 0:
            raise InvalidInputError(name, f"must be a finite number >= 0, got {value!r}")
    layout = getattr(dynamics, "layout", None)
    yaw = 0 if layout is None else int(layout.yaw)
    q = np.full(nx, float(state_pusher_weight))
    qT = np.full(nx, float(terminal_pusher_weight))
    q[yaw], qT[yaw] = float(state_yaw_weight), float(terminal_yaw_weight)
    # In 'dynamic' mode x = [q, qdot]: every velocity entry (yaw rate included) keeps the
    # pusher weight set above, which is what np.full gave them.
    x_goal = x0.copy()
    x_goal[yaw] = goal
    x_ref = (yaw_ramp_reference(x_goal, x0, int(horizon), yaw_index=yaw) if yaw_reference
             else None)
    quad = QuadraticCost(
        Q=np.diag(q), R=float(control_weight) * np.eye(nu), Q_T=np.diag(qT), x_goal=x_goal,
        x_ref=x_ref,
    )
    sdf = SignedDistancePenalty(
        dynamics.signed_distance, dynamics.signed_distance_jacobian, float(sdf_weight)
    )
    return SumCost(quad, sdf)
