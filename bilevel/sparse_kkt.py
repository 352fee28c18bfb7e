r"""Sparse refinement, central point and KKT factorization for large cone programs.

The same algorithms as the dense code of :mod:`bilevel.sensitivity`, on scipy sparse
matrices: the reduced KKT matrix ``K = [[P, A'], [-Z~ A, S~]]`` and the refinement Jacobian
``J = [[P, A'(D - I)], [A, D]]`` are assembled in CSC form (arrow matrices and projection
Jacobians are block diagonal) and factored by SuperLU (``scipy.sparse.linalg.splu``, COLAMD
column order, partial pivoting). One factorization serves every right-hand side: all
derivative directions at once and the adjoint (a transposed solve). A factor whose smallest
``|U_kk|`` is at most 1e-12 times the largest (or an exactly singular one) marks the matrix
singular; solves then return the minimum-norm least-squares solution (LAPACK ``gelsd`` up to
:data:`DENSE_LSTSQ_MAX` rows, else LSMR column by column).

:mod:`bilevel.sensitivity` sends programs here by size (``n + m > DENSE_MAX``) or on request
(:func:`bilevel.sensitivity.linear_algebra_path`); the functions keep its conventions.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from bilevel.cone_algebra import jordan_product, max_step, split_complementary
from bilevel.cone_program import ConeLayout, ConeProgram

#: Singular systems up to this size get a dense least-squares solve, larger ones LSMR.
DENSE_LSTSQ_MAX = 3000


def csc(program: ConeProgram) -> tuple[sp.csc_array, sp.csc_array]:
    """``(P, A)`` as CSC arrays (kept on the program after the first conversion)."""
    cached = program.__dict__.get("_csc")
    if cached is None or cached[0] is not program.P or cached[1] is not program.A:
        P = sp.csc_array(program.P, dtype=float)
        A = sp.csc_array(program.A, dtype=float)
        P.eliminate_zeros()
        A.eliminate_zeros()
        cached = (program.P, program.A, P, A)
        program.__dict__["_csc"] = cached
    return cached[2], cached[3]


def arrow(layout: ConeLayout, v: np.ndarray, zero_diagonal: float = 0.0) -> sp.csc_array:
    """Sparse ``Arw(v)``; zero-cone rows get ``zero_diagonal`` on the diagonal."""
    rows = np.concatenate([layout.arrow_rows, layout.zero])
    cols = np.concatenate([layout.arrow_cols, layout.zero])
    vals = np.concatenate([v[layout.arrow_src], np.full(layout.zero.size, zero_diagonal)])
    return sp.csc_array((vals, (rows, cols)), shape=(layout.m, layout.m))


def project_with_jacobian(layout: ConeLayout, w: np.ndarray) -> tuple[np.ndarray, sp.csc_array]:
    """:func:`bilevel.cone_algebra.project_with_jacobian` with a sparse Jacobian."""
    m = layout.m
    proj = np.zeros(m)
    nn = layout.nonneg
    pos = w[nn] > 0
    proj[nn] = np.where(pos, w[nn], 0.0)
    rows = [nn[pos]]
    cols = [nn[pos]]
    vals = [np.ones(int(pos.sum()))]
    for d, idx in layout.soc.items():
        wb = w[idx]
        t, tail = wb[:, 0], wb[:, 1:]
        nrm = np.sqrt(np.einsum("ij,ij->i", tail, tail))
        inside = nrm <= t
        polar = ~inside & (nrm <= -t)
        mid = ~inside & ~polar
        blocks = np.zeros((idx.shape[0], d, d))
        blocks[inside] = np.eye(d)
        pb = np.where(inside[:, None], wb, 0.0)
        if np.any(mid):
            u = tail[mid] / nrm[mid, None]
            rho = t[mid] / nrm[mid]
            scale = 0.5 * (nrm[mid] + t[mid])
            pb[mid, 0] = scale
            pb[mid, 1:] = scale[:, None] * u
            bm = np.empty((u.shape[0], d, d))
            bm[:, 0, 0] = 0.5
            bm[:, 0, 1:] = 0.5 * u
            bm[:, 1:, 0] = 0.5 * u
            bm[:, 1:, 1:] = 0.5 * ((1 + rho)[:, None, None] * np.eye(d - 1)
                                   - rho[:, None, None] * np.einsum("bi,bj->bij", u, u))
            blocks[mid] = bm
        proj[idx] = pb
        rows.append(np.broadcast_to(idx[:, :, None], blocks.shape).ravel())
        cols.append(np.broadcast_to(idx[:, None, :], blocks.shape).ravel())
        vals.append(blocks.ravel())
    jac = sp.csc_array((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(m, m))
    return proj, jac


class _Factor:
    """SuperLU factor of a square sparse matrix, or least squares where it is singular."""

    def __init__(self, M: sp.csc_array):
        self.M = M
        self.lu: Any = None
        try:
            lu = spla.splu(M, permc_spec="COLAMD")
        except RuntimeError:  # exactly singular
            lu = None
        if lu is not None:
            pivots = np.abs(lu.U.diagonal())
            if pivots.size and pivots.min() > 1e-12 * max(pivots.max(), 1e-300):
                self.lu = lu
        self.singular = self.lu is None
        self._dense: np.ndarray | None = None

    def solve(self, rhs: np.ndarray, trans: bool = False) -> np.ndarray:
        if self.lu is not None:
            return self.lu.solve(np.asarray(rhs, dtype=float), trans="T" if trans else "N")
        M = self.M.T if trans else self.M
        if M.shape[0] <= DENSE_LSTSQ_MAX:
            if self._dense is None:
                self._dense = self.M.toarray()
            Md = self._dense.T if trans else self._dense
            return np.linalg.lstsq(Md, rhs, rcond=None)[0]
        cols = rhs.reshape(rhs.shape[0], -1)
        out = np.column_stack([spla.lsmr(M, c, atol=1e-14, btol=1e-14, maxiter=20 * M.shape[0])[0]
                               for c in cols.T])
        return out.reshape(rhs.shape)


class KKTFactor:
    """``K = [[P, A'], [-Z~ A, S~]]`` at ``(x, s, z)``, factored once for every solve."""

    def __init__(self, program: ConeProgram, x: np.ndarray, s: np.ndarray, z: np.ndarray):
        layout = program.layout
        P, A = csc(program)
        self.A = A
        self.Zt = arrow(layout, z, 1.0)
        St = arrow(layout, s, 0.0)
        self.K = sp.block_array([[P, A.T], [-(self.Zt @ A), St]], format="csc")
        self._factor = _Factor(self.K)
        self.singular = self._factor.singular
        self._P = P

    def solve(self, rhs: np.ndarray, trans: bool = False) -> np.ndarray:
        return self._factor.solve(rhs, trans)

    def outer_gradients(self, w1: np.ndarray, u: np.ndarray, x: np.ndarray,
                        z: np.ndarray) -> tuple[sp.csc_array, sp.csc_array]:
        """``dP = -(w1 x' + x w1')/2`` and ``dA = -(z w1' + u x')`` on the patterns of P, A."""
        P, A = self._P, self.A
        pr, pc = P.nonzero()
        ar, ac = A.nonzero()
        dP = sp.csc_array((-0.5 * (w1[pr] * x[pc] + x[pr] * w1[pc]), (pr, pc)), shape=P.shape)
        dA = sp.csc_array((-(z[ar] * w1[ac] + u[ar] * x[ac]), (ar, ac)), shape=A.shape)
        return dP, dA


def refine(
    program: ConeProgram,
    x: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    *,
    max_steps: int = 10,
    tolerance: float = 1e-13,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, int]:
    """:func:`bilevel.sensitivity.refine` with sparse Jacobians and SuperLU."""
    from bilevel.sensitivity import RESIDUAL_FLOOR, _rows, _scaled_max

    layout = program.layout
    P, A = csc(program)
    q, b = np.asarray(program.q, float), np.asarray(program.b, float)
    m = program.m
    eye = sp.identity(m, format="csc")
    w = np.asarray(s, float) - np.asarray(z, float)
    w[layout.zero] = -np.asarray(z, float)[layout.zero]
    x = np.asarray(x, float)

    def residual(x_: np.ndarray, w_: np.ndarray):
        proj, D = project_with_jacobian(layout, w_)
        rd, dd, rp, pd, _ = _rows(P, q, A, b, x_, proj, proj - w_)
        res = max(_scaled_max(rd, dd, RESIDUAL_FLOOR), _scaled_max(rp, pd, RESIDUAL_FLOOR))
        return res, rd, rp, proj, D

    best, rd, rp, proj, D = residual(x, w)
    steps = 0
    n = program.n
    for _ in range(max_steps):
        if best <= tolerance:
            break
        J = sp.block_array([[P, A.T @ (D - eye)], [A, D]], format="csc")
        step = _Factor(J).solve(-np.concatenate([rd, rp]))
        for alpha in (1.0, 0.5, 0.25, 0.125, 0.0625):
            x_new, w_new = x + alpha * step[:n], w + alpha * step[n:]
            trial = residual(x_new, w_new)
            if trial[0] < best:
                break
        else:
            break
        x, w = x_new, w_new
        best, rd, rp, proj, D = trial
        steps += 1
    return x, proj, proj - w, best, steps


def central_point(
    program: ConeProgram,
    x: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    kappa: float,
    *,
    max_steps: int = 50,
    tolerance: float = 1e-13,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, float]:
    """Damped Newton steps of :func:`bilevel.sensitivity.central_point`; also returns the
    final residual (the caller decides whether it is reached)."""
    from bilevel.sensitivity import kkt_residual

    layout = program.layout
    P, A = csc(program)
    q, b = np.asarray(program.q, float), np.asarray(program.b, float)
    n = program.n
    s2, z2 = split_complementary(layout, np.asarray(s, float) - np.asarray(z, float), kappa)
    z2[layout.zero] = np.asarray(z, float)[layout.zero]
    s2[layout.zero] = 0.0
    x, s, z = np.asarray(x, float), s2, z2
    res = kkt_residual(program, x, s, z, kappa)
    for step in range(max_steps):
        if res <= tolerance:
            return x, s, z, step, res
        r1 = P @ x + q + A.T @ z
        r2 = A @ x + s - b
        r3 = jordan_product(layout, s, z) - kappa * layout.identity
        r3[layout.zero] = s[layout.zero]
        system = KKTFactor(program, x, s, z)
        sol = system.solve(np.concatenate([-r1, -r3 + system.Zt @ r2]))
        dx, dz = sol[:n], sol[n:]
        ds = -r2 - A @ dx
        alpha = min(1.0, 0.99 * max_step(layout, s, ds), 0.99 * max_step(layout, z, dz))
        x, s, z = x + alpha * dx, s + alpha * ds, z + alpha * dz
        s[layout.zero] = 0.0
        res = kkt_residual(program, x, s, z, kappa)
    return x, s, z, max_steps, res
