r"""The backward pass of :mod:`bilevel.optimizers.ilqr.lqr` as one compiled loop (numba).

The same recursion as :func:`~bilevel.optimizers.ilqr.lqr.backward_pass` where the
unconstrained feedforward stays inside the control box at every step: the small products
and the Cholesky solve of each step as loops, with no numpy call per step. Where it does
not apply (a regularized ``Q_uu`` that is not positive definite, or a feedforward that
leaves the box so the box QP is needed) it stops and says where; the caller then runs the
plain pass, so the result is always the plain pass's up to rounding (tests hold the two
to 1e-12). Nothing here is public API. Compiled on first use and cached (``cache=True``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: statuses of :func:`free_backward_pass`
OK, NOT_PD, LEAVES_BOX = 0, 1, 2


@njit(cache=True)
def _cholesky(M, L):
    """Lower Cholesky factor of ``M`` into ``L``; False if ``M`` is not positive definite."""
    n = M.shape[0]
    for j in range(n):
        acc = M[j, j]
        for p in range(j):
            acc -= L[j, p] * L[j, p]
        if not acc > 0.0:
            return False
        d = np.sqrt(acc)
        L[j, j] = d
        for i in range(j + 1, n):
            acc = M[i, j]
            for p in range(j):
                acc -= L[i, p] * L[j, p]
            L[i, j] = acc / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True)
def _cholesky_solve(L, R):
    """``R <- -(L L')^{-1} R`` in place (all columns)."""
    n, c = R.shape
    for col in range(c):
        for i in range(n):
            acc = R[i, col]
            for p in range(i):
                acc -= L[i, p] * R[p, col]
            R[i, col] = acc / L[i, i]
        for i in range(n - 1, -1, -1):
            acc = R[i, col]
            for p in range(i + 1, n):
                acc -= L[p, i] * R[p, col]
            R[i, col] = acc / L[i, i]
        for i in range(n):
            R[i, col] = -R[i, col]


@njit(cache=True)
def free_backward_pass(As, Bs, lx, lxx, lu, luu, lux, lo, hi, mu, bounded):
    """The Gauss-Newton backward pass with every feedforward inside its box.

    Shapes as :func:`bilevel.optimizers.ilqr.lqr.backward_pass` (``lo``, ``hi`` (T, nu):
    the box on ``k_t``). Returns ``(status, t, k, K, dV)``: status ``OK``, or ``NOT_PD`` /
    ``LEAVES_BOX`` at time ``t`` (then ``k``, ``K``, ``dV`` are partial).
    """
    T, nx, nu = Bs.shape[0], Bs.shape[1], Bs.shape[2]
    k = np.zeros((T, nu))
    K = np.zeros((T, nu, nx))
    dV = np.zeros(2)
    Vx = lx[T].copy()
    Vxx = lxx[T].copy()
    VxxA = np.empty((nx, nx))
    VxxB = np.empty((nx, nu))
    Qx = np.empty(nx)
    Qu = np.empty(nu)
    Qxx = np.empty((nx, nx))
    Quu = np.empty((nu, nu))
    Qux = np.empty((nu, nx))
    Quu_reg = np.empty((nu, nu))
    L = np.empty((nu, nu))
    rhs = np.empty((nu, 1 + nx))
    Vx_new = np.empty(nx)
    Vxx_new = np.empty((nx, nx))
    QuuK_Qux = np.empty((nu, nx))
    for t in range(T - 1, -1, -1):
        A, B = As[t], Bs[t]
        for i in range(nx):
            for j in range(nx):
                acc = 0.0
                for p in range(nx):
                    acc += Vxx[i, p] * A[p, j]
                VxxA[i, j] = acc
            for j in range(nu):
                acc = 0.0
                for p in range(nx):
                    acc += Vxx[i, p] * B[p, j]
                VxxB[i, j] = acc
        for i in range(nx):
            acc = lx[t, i]
            for p in range(nx):
                acc += A[p, i] * Vx[p]
            Qx[i] = acc
            for j in range(nx):
                acc = lxx[t, i, j]
                for p in range(nx):
                    acc += A[p, i] * VxxA[p, j]
                Qxx[i, j] = acc
        for i in range(nu):
            acc = lu[t, i]
            for p in range(nx):
                acc += B[p, i] * Vx[p]
            Qu[i] = acc
            for j in range(nu):
                acc = luu[t, i, j]
                for p in range(nx):
                    acc += B[p, i] * VxxB[p, j]
                Quu[i, j] = acc
            for j in range(nx):
                acc = lux[t, i, j]
                for p in range(nx):
                    acc += B[p, i] * VxxA[p, j]
                Qux[i, j] = acc
        for i in range(nu):
            for j in range(i + 1):
                sym = 0.5 * (Quu[i, j] + Quu[j, i])
                Quu[i, j] = Quu[j, i] = sym
        for i in range(nu):
            for j in range(nu):
                Quu_reg[i, j] = Quu[i, j]
            Quu_reg[i, i] += mu
        if not _cholesky(Quu_reg, L):
            return NOT_PD, t, k, K, dV
        for i in range(nu):
            rhs[i, 0] = Qu[i]
            for j in range(nx):
                rhs[i, 1 + j] = Qux[i, j]
        _cholesky_solve(L, rhs)
        if bounded:
            for i in range(nu):
                if not (rhs[i, 0] >= lo[t, i] and rhs[i, 0] <= hi[t, i]):
                    return LEAVES_BOX, t, k, K, dV
        kt = rhs[:, 0]
        Kt = rhs[:, 1:]
        for i in range(nu):
            k[t, i] = kt[i]
            for j in range(nx):
                K[t, i, j] = Kt[i, j]
        quu_k = np.zeros(nu)
        for i in range(nu):
            dV[0] += kt[i] * Qu[i]
            for j in range(nu):
                quu_k[i] += Quu[i, j] * kt[j]
        acc = 0.0
        for i in range(nu):
            acc += kt[i] * quu_k[i]
        dV[1] += 0.5 * acc
        # V_x = Q_x + K'Q_uu k + K'Q_u + Q_ux'k;  V_xx = Q_xx + K'Q_uu K + K'Q_ux + Q_ux'K
        for i in range(nx):
            acc = Qx[i]
            for p in range(nu):
                acc += Kt[p, i] * (quu_k[p] + Qu[p]) + Qux[p, i] * kt[p]
            Vx_new[i] = acc
        for p in range(nu):
            for j in range(nx):
                acc = Qux[p, j]  # (Q_uu K + Q_ux)[p, j]
                for r in range(nu):
                    acc += Quu[p, r] * Kt[r, j]
                QuuK_Qux[p, j] = acc
        for i in range(nx):
            for j in range(nx):
                acc = Qxx[i, j]
                for p in range(nu):
                    acc += Kt[p, i] * QuuK_Qux[p, j] + Qux[p, i] * Kt[p, j]
                Vxx_new[i, j] = acc
        for i in range(nx):
            Vx[i] = Vx_new[i]
            for j in range(i + 1):
                sym = 0.5 * (Vxx_new[i, j] + Vxx_new[j, i])
                Vxx[i, j] = Vxx[j, i] = sym
    return OK, -1, k, K, dV
