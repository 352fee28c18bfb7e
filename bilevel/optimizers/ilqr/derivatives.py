"""Derivatives along a trajectory: dynamics Jacobians and cost derivatives, stacked.

:func:`linearize` gives ``A_t, B_t = dynamics.jacobians(x_t, u_t, t, kappa=kappa)`` as
(T, nx, nx) and (T, nx, nu) arrays; :func:`quadratize` the cost's gradients and
Gauss-Newton Hessians as a :class:`~bilevel.optimizers.ilqr.lqr.CostDerivatives`. Both
check shapes (an ``InvalidInputError`` naming ``dynamics`` or ``cost``) and finiteness (a
``SolverError`` with status ``"nonfinite"``).
"""

from __future__ import annotations

import numpy as np

from bilevel.errors import BilevelError, InvalidInputError, SolverError
from bilevel.optimizers.base import Cost, stage_derivatives_batch
from bilevel.optimizers.ilqr.lqr import CostDerivatives

__all__ = ["linearize", "quadratize"]


def linearize(
    dynamics, xs: np.ndarray, us: np.ndarray, kappa: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians along a trajectory.

    Returns
    -------
    As : ndarray, (T, nx, nx)
    Bs : ndarray, (T, nx, nu)
        ``As[t], Bs[t] = dynamics.jacobians(xs[t], us[t], t, kappa=kappa)``. Raises
        :class:`~bilevel.errors.SolverError` (status ``"nonfinite"``) on non-finite output.
    """
    T, nu = us.shape
    nx = xs.shape[1]
    As = np.empty((T, nx, nx))
    Bs = np.empty((T, nx, nu))
    # last step first: a dynamics that caches its last solve has it for (x_{T-1}, u_{T-1})
    for t in range(T - 1, -1, -1):
        A, B = dynamics.jacobians(xs[t], us[t], t, kappa=kappa)
        A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
        if A.shape != (nx, nx) or B.shape != (nx, nu):
            raise InvalidInputError(
                "dynamics", f"jacobians returned shapes {A.shape}, {B.shape}; expected "
                            f"{(nx, nx)}, {(nx, nu)}"
            )
        As[t], Bs[t] = A, B
    if not (np.all(np.isfinite(As)) and np.all(np.isfinite(Bs))):
        raise SolverError("nonfinite", "jacobians returned non-finite values")
    return As, Bs


def quadratize(cost: Cost, xs: np.ndarray, us: np.ndarray) -> CostDerivatives:
    """Stacked stage derivatives (``cost.stage_derivatives_batch`` when the cost has it,
    else ``cost.stage_derivatives`` step by step) and ``cost.terminal_derivatives``.

    Raises :class:`~bilevel.errors.InvalidInputError` (field ``cost``) on a wrong shape and
    :class:`~bilevel.errors.SolverError` (``"nonfinite"``) on non-finite values.
    """
    T, nu = us.shape
    nx = xs.shape[1]
    d = CostDerivatives(
        lx=np.empty((T + 1, nx)), lu=np.empty((T, nu)), lxx=np.empty((T + 1, nx, nx)),
        luu=np.empty((T, nu, nu)), lux=np.empty((T, nu, nx)),
    )
    try:
        s = stage_derivatives_batch(cost, xs[:T], us)
        d.lx[:T], d.lu[:], d.lxx[:T], d.luu[:], d.lux[:] = s.lx, s.lu, s.lxx, s.luu, s.lux
        d.lx[T], d.lxx[T] = cost.terminal_derivatives(xs[T])
    except ValueError as exc:
        if isinstance(exc, BilevelError):
            raise
        raise InvalidInputError("cost", f"derivatives have the wrong shape: {exc}") from None
    for a in (d.lx, d.lu, d.lxx, d.luu, d.lux):
        if not np.all(np.isfinite(a)):
            raise SolverError("nonfinite", "cost derivatives are not finite")
    return d
