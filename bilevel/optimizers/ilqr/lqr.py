r"""The LQR backward pass of iLQR: one pure function over stacked arrays.

Inputs along a nominal trajectory ``(x_bar_t, u_bar_t)``, ``t = 0..T-1``: dynamics Jacobians
``A`` (T, nx, nx), ``B`` (T, nx, nu), the cost derivatives of :class:`CostDerivatives`
(``lx`` (T+1, nx) and ``lxx`` (T+1, nx, nx) with the terminal cost in row T, ``lu`` (T, nu),
``luu`` (T, nu, nu), ``lux`` (T, nu, nx)), the nominal controls and the control box.

Gauss-Newton recursion (no second derivatives of f), from ``V_x = l_{T,x}``,
``V_xx = l_{T,xx}``:

.. math::

    Q_x = l_x + A^\top V_x,\quad Q_u = l_u + B^\top V_x,\quad
    Q_{xx} = l_{xx} + A^\top V_{xx} A,\quad Q_{uu} = l_{uu} + B^\top V_{xx} B,\quad
    Q_{ux} = l_{ux} + B^\top V_{xx} A .

With the control-space Levenberg-Marquardt term ``\tilde Q_{uu} = Q_{uu} + \mu I`` the
feedforward solves the box QP

.. math::

    k_t = \arg\min_{\underline u - \bar u_t \le k \le \overline u - \bar u_t}
          \tfrac12 k^\top \tilde Q_{uu} k + Q_u^\top k

(:func:`~bilevel.optimizers.ilqr.box_qp.box_qp`, only when the unconstrained
``k = -\tilde Q_{uu}^{-1} Q_u`` leaves the box); on the free set ``f`` the feedback is
``K_f = -\tilde Q_{uu,ff}^{-1} Q_{ux,f}`` and clamped rows of ``K`` are zero. The value
function uses the unregularized ``Q``:

.. math::

    V_x = Q_x + K^\top Q_{uu} k + K^\top Q_u + Q_{ux}^\top k,\quad
    V_{xx} = Q_{xx} + K^\top Q_{uu} K + K^\top Q_{ux} + Q_{ux}^\top K,

and the expected decrease of a step ``alpha`` is
``Delta(alpha) = -alpha sum_t k_t' Q_u - alpha^2 / 2 sum_t k_t' Q_uu k_t``. The pass fails
(``ok = False``) when ``\tilde Q_{uu}`` (or its free block) is not positive definite.

With the compiled kernels on (:func:`bilevel.use_compiled`, the default) the pass runs as one
compiled loop (:mod:`~bilevel.optimizers.ilqr.lqr_kernels`) as long as every feedforward
stays inside the box; otherwise, and with them off, as the numpy loop below. The two agree
to rounding (tests: 1e-12).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dpotrf as potrf
from scipy.linalg.lapack import dpotrs as potrs

from bilevel.optimizers.ilqr.box_qp import box_qp

__all__ = ["BackwardPass", "CostDerivatives", "backward_pass"]


@dataclass
class CostDerivatives:
    """Stacked cost derivatives along a trajectory (Gauss-Newton Hessians).

    Shapes: ``lx`` (T+1, nx) (row T terminal), ``lxx`` (T+1, nx, nx), ``lu`` (T, nu),
    ``luu`` (T, nu, nu), ``lux`` (T, nu, nx).
    """

    lx: np.ndarray
    lu: np.ndarray
    lxx: np.ndarray
    luu: np.ndarray
    lux: np.ndarray


@dataclass
class BackwardPass:
    """Result of :func:`backward_pass`.

    ``k`` (T, nu) feedforward, ``K`` (T, nu, nx) feedback, ``dV`` (2,) with the expected
    decrease ``Delta(alpha) = -(alpha dV[0] + alpha^2 dV[1])``, ``ok`` False when a
    regularized ``Q_uu`` (free block) was not positive definite at time ``failed_at``,
    ``gradient_norm`` = ``mean_t max_i |k_ti| / (|u_ti| + 1)``, ``clamped`` (T, nu) bool.
    """

    k: np.ndarray
    K: np.ndarray
    dV: np.ndarray
    ok: bool
    failed_at: int | None
    gradient_norm: float
    clamped: np.ndarray

    def expected_decrease(self, alpha: float) -> float:
        return float(-(alpha * self.dV[0] + alpha * alpha * self.dV[1]))


def backward_pass(
    As: np.ndarray,
    Bs: np.ndarray,
    d: CostDerivatives,
    us: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    mu: float,
    k_warm: np.ndarray | None = None,
) -> BackwardPass:
    """Gauss-Newton backward pass with control-space regularization and a box on u.

    Parameters
    ----------
    As : ndarray, (T, nx, nx)
    Bs : ndarray, (T, nx, nu)
    d : CostDerivatives
    us : ndarray, (T, nu)
        Nominal controls (inside the box).
    lower, upper : ndarray, (nu,)
    mu : float
        Levenberg-Marquardt term added to ``Q_uu``.
    k_warm : ndarray, (T, nu), optional
        Warm start of the box QPs (previous feedforward).

    Returns
    -------
    BackwardPass
        See the module docstring for the recursion.
    """
    kernels = _compiled_kernels()
    if kernels is not None:
        from bilevel.sensitivity import _f  # float64, C-contiguous, writable: one signature

        status, _, k, K, dV = kernels.free_backward_pass(
            _f(As), _f(Bs), _f(d.lx), _f(d.lxx), _f(d.lu), _f(d.luu), _f(d.lux),
            _f(lower - us), _f(upper - us), float(mu),
            bool(np.any(np.isfinite(lower)) or np.any(np.isfinite(upper))))
        if status == kernels.OK:
            return BackwardPass(k, K, dV, True, None, _gradient_norm(k, us),
                                np.zeros(us.shape, dtype=bool))
    return plain_backward_pass(As, Bs, d, us, lower, upper, mu, k_warm)


def _compiled_kernels():
    from bilevel.sensitivity import compiled_enabled

    if not compiled_enabled():
        return None
    from bilevel.optimizers.ilqr import lqr_kernels

    return lqr_kernels


def _gradient_norm(k: np.ndarray, us: np.ndarray) -> float:
    return float(np.mean(np.max(np.abs(k) / (np.abs(us) + 1.0), axis=1)))


def plain_backward_pass(
    As: np.ndarray,
    Bs: np.ndarray,
    d: CostDerivatives,
    us: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    mu: float,
    k_warm: np.ndarray | None = None,
) -> BackwardPass:
    """:func:`backward_pass` as a numpy loop (the reference, and the path with the box QP)."""
    T, nu = us.shape
    nx = As.shape[1]
    k = np.zeros((T, nu))
    K = np.zeros((T, nu, nx))
    clamped = np.zeros((T, nu), dtype=bool)
    dV = np.zeros(2)
    bounded = bool(np.any(np.isfinite(lower)) or np.any(np.isfinite(upper)))
    lo_all, hi_all = lower - us, upper - us  # the box on k_t
    mu_eye = mu * np.eye(nu)
    rhs = np.empty((nu, 1 + nx))  # [Q_u, Q_ux], solved together
    Vx = d.lx[T].copy()
    Vxx = d.lxx[T].copy()

    def fail(t):
        return BackwardPass(k, K, dV, False, t, np.inf, clamped)

    # LAPACK's potrf / potrs directly: the routines behind np.linalg.cholesky and
    # scipy's cho_solve (the same numbers) without their per-call checks
    for t in range(T - 1, -1, -1):
        A, B = As[t], Bs[t]
        VxxA = Vxx @ A
        Qx = d.lx[t] + A.T @ Vx
        Qu = d.lu[t] + B.T @ Vx
        Qxx = d.lxx[t] + A.T @ VxxA
        Quu = d.luu[t] + B.T @ Vxx @ B
        Qux = d.lux[t] + B.T @ VxxA
        Quu = 0.5 * (Quu + Quu.T)
        Quu_reg = Quu + mu_eye
        kt = Kt = None
        L, info = potrf(Quu_reg, lower=1)
        if info == 0:
            rhs[:, 0] = Qu
            rhs[:, 1:] = Qux
            sol, _ = potrs(L, rhs, lower=1)
            sol = -sol
            kt, Kt = sol[:, 0], sol[:, 1:]
            if bounded and not ((kt >= lo_all[t]).all() and (kt <= hi_all[t]).all()):
                kt = Kt = None
        elif not bounded:
            return fail(t)
        if kt is None:
            res = box_qp(Quu_reg, Qu, lo_all[t], hi_all[t],
                         None if k_warm is None else k_warm[t])
            if not res.ok:
                return fail(t)
            kt = res.x
            Kt = np.zeros((nu, nx))
            if res.free.any() and res.chol is not None:
                Kt[res.free] = -potrs(res.chol, Qux[res.free], lower=1)[0]
            clamped[t] = ~res.free
        k[t], K[t] = kt, Kt
        dV[0] += kt @ Qu
        dV[1] += 0.5 * kt @ Quu @ kt
        KtQuu = Kt.T @ Quu
        Vx = Qx + KtQuu @ kt + Kt.T @ Qu + Qux.T @ kt
        Vxx = Qxx + KtQuu @ Kt + Kt.T @ Qux + Qux.T @ Kt
        Vxx = 0.5 * (Vxx + Vxx.T)
    return BackwardPass(k, K, dV, True, None, _gradient_norm(k, us), clamped)
