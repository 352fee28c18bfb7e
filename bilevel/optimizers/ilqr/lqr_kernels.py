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
def _times(M, N, out):
    """``out = M N``."""
    for i in range(M.shape[0]):
        for j in range(N.shape[1]):
            acc = 0.0
            for p in range(M.shape[1]):
                acc += M[i, p] * N[p, j]
            out[i, j] = acc


@njit(cache=True)
def _plus_transposed_times(C, M, N, out):
    """``out = C + M' N``."""
    for i in range(M.shape[1]):
        for j in range(N.shape[1]):
            acc = C[i, j]
            for p in range(M.shape[0]):
                acc += M[p, i] * N[p, j]
            out[i, j] = acc


@njit(cache=True)
def _plus_transposed_times_vector(c, M, v, out):
    """``out = c + M' v``."""
    for i in range(M.shape[1]):
        acc = c[i]
        for p in range(M.shape[0]):
            acc += M[p, i] * v[p]
        out[i] = acc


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
        _times(Vxx, A, VxxA)
        _times(Vxx, B, VxxB)
        _plus_transposed_times_vector(lx[t], A, Vx, Qx)  # Q_x = l_x + A'V_x
        _plus_transposed_times(lxx[t], A, VxxA, Qxx)  # Q_xx = l_xx + A'V_xx A
        _plus_transposed_times_vector(lu[t], B, Vx, Qu)  # Q_u = l_u + B'V_x
        _plus_transposed_times(luu[t], B, VxxB, Quu)  # Q_uu = l_uu + B'V_xx B
        _plus_transposed_times(lux[t], B, VxxA, Qux)  # Q_ux = l_ux + B'V_xx A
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
