r"""Sparse refinement, central point and KKT derivatives for large cone programs.

The same conditions as the dense code of :mod:`bilevel.sensitivity`, in the variables
``(x, w)``, ``w = s - z``: with ``D`` the Jacobian of ``s(w)`` (the cone projection at an
optimum, its smoothing ``s o z = kappa e`` at a central point; ``dz = (D - I) dw``), every
linear system here is

.. math::

    J \begin{bmatrix} dx \\ dw \end{bmatrix} = \begin{bmatrix} r_1 \\ r_2 \end{bmatrix},
    \qquad J = \begin{bmatrix} P & A^\top E \\ A & D \end{bmatrix},\quad E = D - I,

refinement's semismooth Newton step, the central-point Newton step and the KKT derivative
alike. ``D`` is block diagonal, symmetric, with eigenvalues in [0, 1] and commutes with
``E``; scaling the second block row by ``E`` gives the symmetric quasi-definite matrix

.. math::

    M = \begin{bmatrix} P & A^\top E \\ E A & E D \end{bmatrix}, \qquad E D \preceq 0,

which is equilibrated symmetrically (powers of two) and factored by QDLDL (``qdldl``:
approximate minimum degree order, LDL', no pivoting) after a static regularization
``+-delta`` of its diagonal blocks, removed again by iterative refinement against ``M``.
Directions in which ``D = I`` (inactive rows: ``dz = 0``) drop out of the scaled row and
are restored from the unscaled one. One factorization serves all right-hand sides and the
adjoint (``J'`` through the same ``M``).

Degenerate points (a cone block where ``s + z`` is not interior) have no unique ``D``; there
the reduced KKT matrix ``K = [[P, A'], [-Z~ A, S~]]`` of :mod:`bilevel.sensitivity` is
factored by SuperLU (``scipy.sparse.linalg.splu``) and a singular one is solved in the
least-squares sense (minimum norm; LAPACK ``gelsd`` up to :data:`DENSE_LSTSQ_MAX` rows,
else LSMR), as on the dense paths.

:mod:`bilevel.sensitivity` sends programs here by size (``n + m > DENSE_MAX``) or on request
(:func:`bilevel.sensitivity.linear_algebra_path`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import qdldl
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from bilevel.cone_algebra import soc_projection_blocks, split_complementary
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
    for idx in layout.soc.values():
        proj[idx], blocks = soc_projection_blocks(w[idx])
        rows.append(np.broadcast_to(idx[:, :, None], blocks.shape).ravel())
        cols.append(np.broadcast_to(idx[:, None, :], blocks.shape).ravel())
        vals.append(blocks.ravel())
    jac = sp.csc_array((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(m, m))
    return proj, jac


#: Static regularization of the equilibrated M (entries of magnitude about 1).
REGULARIZATION = 1e-10
#: Iterative-refinement sweeps against the unregularized M (stops earlier when converged).
REFINEMENT_SWEEPS = 6
#: Sweeps of a chord solve (another D's factorization preconditioning this M).
CHORD_SWEEPS = 10
#: A chord Newton direction is kept when it misses its equations by at most this fraction of
#: their right-hand side: an inexact Newton step with forcing term 1e-3, which lowers the
#: residual at least a thousandfold where the exact step would solve it (the line search
#: still keeps only steps that lower it).
CHORD_TOLERANCE = 1e-3


def _spectral_parts(layout: ConeLayout, s: np.ndarray, z: np.ndarray):
    """Per SOC block: unit direction u of the common Jordan frame and the eigenvalues of s, z."""
    out = {}
    for d, idx in layout.soc.items():
        sb, zb = s[idx], z[idx]
        tail = sb[:, 1:] - zb[:, 1:]
        nrm = np.linalg.norm(tail, axis=1)
        alt = sb[:, 1:] + zb[:, 1:]
        use_alt = nrm <= 1e-300
        tail = np.where(use_alt[:, None], alt, tail)
        nrm = np.linalg.norm(tail, axis=1)
        u = np.zeros_like(tail)
        ok = nrm > 0
        u[ok] = tail[ok] / nrm[ok, None]
        u[~ok, 0] = 1.0
        ss = np.einsum("ij,ij->i", sb[:, 1:], u)
        zs = np.einsum("ij,ij->i", zb[:, 1:], u)
        out[d] = (idx, u, sb[:, 0] - ss, sb[:, 0] + ss, zb[:, 0] - zs, zb[:, 0] + zs)
    return out


def jordan_jacobian(layout: ConeLayout, s: np.ndarray,
                    z: np.ndarray) -> tuple[sp.csc_array, sp.csc_array]:
    r"""``D = ds/dw`` at a complementary pair or a central-path point, and the projector
    onto its eigenvalue-1 directions (where ``dz = 0``).

    ``s`` and ``z`` share a Jordan frame (``s o z = kappa e``, ``kappa >= 0``); with
    eigenvalues :math:`\sigma_k, \zeta_k` of ``s, z`` the frame directions get
    :math:`\sigma_k / (\sigma_k + \zeta_k)` and the rest of an SOC block
    :math:`(\sigma_2 - \sigma_1) / (\lambda_2 - \lambda_1)`, :math:`\lambda = \sigma - \zeta`
    (for ``kappa = 0`` the B-Jacobian of the projection at ``s - z``; for ``kappa > 0`` the
    derivative of the smoothed split). Zero-cone rows get 0. Requires ``s + z`` interior
    (non-degenerate blocks).
    """
    m = layout.m
    nn = layout.nonneg
    dn = s[nn] / (s[nn] + z[nn])
    rows, cols, vals = [nn], [nn], [dn]
    one = nn[dn == 1.0]
    prow, pcol, pval = [one], [one], [np.ones(one.size)]
    for d, (idx, u, s1, s2, z1, z2) in _spectral_parts(layout, s, z).items():
        f1, f2 = s1 / (s1 + z1), s2 / (s2 + z2)
        lam = (s2 - z2) - (s1 - z1)
        close = np.abs(lam) <= 1e-14 * np.maximum(np.abs(s2) + np.abs(z2), 1e-300)
        a = np.where(close, 0.5 * (f1 + f2), (s2 - s1) / np.where(close, 1.0, lam))
        # D = f1 c1 c1' + f2 c2 c2' (frame, c = (1, -+u)/sqrt2) + a (I - frame projector)
        b, c = 0.5 * (f1 + f2), 0.5 * (f2 - f1)
        blocks = np.empty((idx.shape[0], d, d))
        blocks[:, 0, 0] = b
        blocks[:, 0, 1:] = c[:, None] * u
        blocks[:, 1:, 0] = c[:, None] * u
        uu = np.einsum("bi,bj->bij", u, u)
        blocks[:, 1:, 1:] = a[:, None, None] * (np.eye(d - 1) - uu) + b[:, None, None] * uu
        rows.append(np.broadcast_to(idx[:, :, None], blocks.shape).ravel())
        cols.append(np.broadcast_to(idx[:, None, :], blocks.shape).ravel())
        vals.append(blocks.ravel())
        # eigenvalue-1 directions: a frame vector with f = 1, the rest of the block if a = 1
        ones = np.ones((idx.shape[0], 1))
        v1 = np.concatenate([ones, -u], axis=1) / np.sqrt(2)
        v2 = np.concatenate([ones, u], axis=1) / np.sqrt(2)
        outer1 = np.einsum("bi,bj->bij", v1, v1)
        outer2 = np.einsum("bi,bj->bij", v2, v2)
        proj = ((f1 == 1.0)[:, None, None] * outer1 + (f2 == 1.0)[:, None, None] * outer2
                + (a == 1.0)[:, None, None] * (np.eye(d)[None] - outer1 - outer2))
        prow.append(np.broadcast_to(idx[:, :, None], proj.shape).ravel())
        pcol.append(np.broadcast_to(idx[:, None, :], proj.shape).ravel())
        pval.append(proj.ravel())
    D = sp.csc_array((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                     shape=(m, m))
    P1 = sp.csc_array((np.concatenate(pval), (np.concatenate(prow), np.concatenate(pcol))),
                      shape=(m, m))
    P1.eliminate_zeros()
    return D, P1


def _refined(M, rhs: np.ndarray, approximate_solve, sweeps: int) -> np.ndarray:
    """``M y = rhs`` by ``approximate_solve`` (a nearby matrix's factorization) and up to
    ``sweeps`` of iterative refinement against ``M``, stopping at 1e-15 of ``rhs`` or when a
    sweep no longer lowers the residual."""
    y = approximate_solve(rhs)
    scale = max(float(np.abs(rhs).max()), 1e-300)
    best = np.inf
    for _ in range(sweeps):
        r = rhs - M @ y
        err = float(np.abs(r).max())
        if err <= 1e-15 * scale or err >= best:
            break
        best = err
        y = y + approximate_solve(r)
    return y


class SymmetricSystem:
    """``J = [[P, A'E], [A, D]]`` solved through the quasi-definite ``M`` (module docstring).

    ``P1`` (optional) projects onto the eigenvalue-1 directions of ``D``; only the
    transposed solve needs it. ``reuse`` is a previous system whose factorization is updated
    in place when ``M`` has the same pattern.
    """

    def __init__(self, P: sp.csc_array, A: sp.csc_array, D: sp.csc_array,
                 P1: sp.csc_array | None = None, reuse: SymmetricSystem | None = None,
                 chord: SymmetricSystem | None = None):
        n, m = P.shape[0], A.shape[0]
        N = n + m
        self.n, self.m = n, m
        self.A, self.D, self.P1 = A, D, P1
        self.E = E = (D - sp.identity(m, format="csc")).tocsc()
        # M = [[P, (EA)'], [EA, ED]] (E and D are symmetric), assembled from COO pieces in
        # one conversion: the block constructors cost more than the factorization here
        Pc, EA, ED = sp.coo_array(P), sp.coo_array(E @ A), sp.coo_array(E @ D)
        M = sp.csc_array((np.concatenate([Pc.data, EA.data, EA.data, ED.data]),
                          (np.concatenate([Pc.row, EA.col, EA.row + n, ED.row + n]),
                           np.concatenate([Pc.col, EA.row + n, EA.col, ED.col + n]))),
                         shape=(N, N))
        M.sum_duplicates()
        self.M = M
        if chord is not None:
            # no factorization: ``chord``'s (of a nearby D) preconditions iterative
            # refinement against this M; the caller checks that the solves converge and
            # calls :meth:`factorize` where they do not
            self._d, self._factor, self._pattern = chord._d, chord._factor, chord._pattern
            self._sweeps = CHORD_SWEEPS
        else:
            self.factorize(reuse)

    def factorize(self, reuse: SymmetricSystem | None = None) -> None:
        """Equilibrate and factor this ``M`` (in place of ``reuse``'s factorization where
        the pattern is the same). Raises ``RuntimeError`` on a zero pivot."""
        M, n, m = self.M, self.n, self.m
        N = n + m
        self._sweeps = REFINEMENT_SWEEPS
        # symmetric equilibration (powers of two): rows and columns of M to magnitude ~1
        # (M is symmetric, so its row maxima are its column maxima)
        counts = np.diff(M.indptr)
        magnitude = np.abs(M.data)
        rmax = np.zeros(N)
        filled = counts > 0
        if magnitude.size:
            rmax[filled] = np.maximum.reduceat(magnitude, M.indptr[:-1][filled])
        self._d = np.where(filled, 2.0 ** -np.round(0.5 * np.log2(np.where(filled, rmax, 1.0))),
                           1.0)
        columns = np.repeat(np.arange(N), counts)
        upper = M.indices <= columns
        rows_u, cols_u = M.indices[upper], columns[upper]
        scaled = M.data[upper] * self._d[rows_u] * self._d[cols_u]  # exact: powers of two
        diagonal = np.arange(N)
        sign = np.concatenate([np.ones(n), -np.ones(m)])
        # a zero pivot (rounding swamps the regularization) gets a 100x larger one, twice;
        # iterative refinement removes whichever is used
        for attempt in range(3):
            delta = REGULARIZATION * 100.0 ** attempt
            upper_m = sp.csc_array((np.concatenate([scaled, delta * sign]),
                                    (np.concatenate([rows_u, diagonal]),
                                     np.concatenate([cols_u, diagonal]))), shape=(N, N))
            upper_m.sum_duplicates()
            self._pattern = (upper_m.indptr, upper_m.indices)
            try:
                if (attempt == 0 and reuse is not None
                        and reuse._pattern[0].shape == upper_m.indptr.shape
                        and reuse._pattern[1].shape == upper_m.indices.shape
                        and np.array_equal(reuse._pattern[0], upper_m.indptr)
                        and np.array_equal(reuse._pattern[1], upper_m.indices)):
                    self._factor = reuse._factor
                    self._factor.update(upper_m, upper=True)
                else:
                    # upper=True: the triangle is given (qdldl would otherwise take it
                    # again in Python, about 100 us per call whatever the size)
                    self._factor = qdldl.Solver(upper_m, upper=True)
                break
            except RuntimeError:  # "not quasi-definite": a zero pivot
                if attempt == 2:
                    raise

    def _solve_M(self, rhs: np.ndarray) -> np.ndarray:
        """``M y = rhs`` (consistent), by the regularized factor and iterative refinement."""
        d = self._d
        return _refined(self.M, rhs, lambda r: d * self._factor.solve(d * r), self._sweeps)

    def _columns(self, fn, a: np.ndarray, b: np.ndarray):
        if a.ndim == 1:
            return fn(a, b)
        out = [fn(a[:, k], b[:, k]) for k in range(a.shape[1])]
        return tuple(np.column_stack([o[i] for o in out]) for i in range(len(out[0])))

    def solve(self, r1: np.ndarray, r2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dx, dw)`` with ``J [dx; dw] = [r1; r2]`` (vectors or (., p) matrices)."""
        def one(a, b):
            v = self._solve_M(np.concatenate([a, self.E @ b]))
            dx, dw = v[: self.n], v[self.n :]
            # the rows scaled away by E (D = I there) hold exactly: restore them
            return dx, dw + (b - self.A @ dx - self.D @ dw)

        return self._columns(one, np.asarray(r1, float), np.asarray(r2, float))

    def solve_transposed(self, g1: np.ndarray, g2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(w1, w2)`` with ``J' [w1; w2] = [g1; g2]``."""
        c = self.P1 @ g2 if self.P1 is not None else np.zeros_like(g2)
        v = self._solve_M(np.concatenate([g1 - self.A.T @ c, g2 - c]))
        return v[: self.n], self.E @ v[self.n :] + c


class _Factor:
    """SuperLU factor of a square sparse matrix, or least squares where it is singular.

    SuperLU reads uninitialized memory when a column vanishes during elimination, which
    happens on exactly singular matrices (xiaoyeli/superlu#33; seen here as a segfault that
    depended on what earlier programs had left in the heap). So it factors
    ``M + delta I`` with ``delta = 1e-14 max|M|``, which no elimination empties, and every
    solve is refined against ``M`` itself; a matrix whose shifted factor has a pivot below
    ``SINGULAR_PIVOT_RATIO`` of the largest (an empty row or column gives one of ``delta``)
    is singular and goes to least squares.
    """

    def __init__(self, M: sp.csc_array):
        from bilevel.sensitivity import SINGULAR_PIVOT_RATIO, single_threaded_blas

        self.M = M
        self.lu: Any = None
        lu = None
        if M.nnz:
            delta = 1e-14 * float(abs(M).max())
            shifted = (M + sp.diags(np.full(M.shape[0], delta), format="csc")).tocsc()
            try:
                # KKT matrices are structurally symmetric: minimum degree on A + A' and a
                # threshold (0.1) that keeps the diagonal pivots where they are large enough
                with single_threaded_blas():
                    lu = spla.splu(shifted, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.1,
                                   options={"SymmetricMode": True})
            except RuntimeError:  # exactly singular even shifted
                lu = None
        if lu is not None:
            pivots = np.abs(lu.U.diagonal())
            if pivots.size and pivots.min() > SINGULAR_PIVOT_RATIO * max(pivots.max(), 1e-300):
                self.lu = lu
        self.singular = self.lu is None
        self._dense: np.ndarray | None = None

    def solve(self, rhs: np.ndarray, trans: bool = False) -> np.ndarray:
        from bilevel.sensitivity import single_threaded_blas

        with single_threaded_blas():
            return self._solve(rhs, trans)

    def _solve(self, rhs: np.ndarray, trans: bool) -> np.ndarray:
        M = self.M.T if trans else self.M
        rhs = np.asarray(rhs, dtype=float)
        if self.lu is not None:
            mode = "T" if trans else "N"
            # against M, not the shifted factor
            return _refined(M, rhs, lambda r: self.lu.solve(r, trans=mode), REFINEMENT_SWEEPS)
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
    """The KKT derivative system at ``(x, s, z)``, factored once for every solve.

    Non-degenerate points: :class:`SymmetricSystem` with ``D`` from
    :func:`jordan_jacobian`. Degenerate points, or a singular ``J`` (dependent active rows,
    e.g. redundant equality rows: seen as a random right-hand side that iterative
    refinement cannot meet to 1e-8 of its size): ``K = [[P, A'], [-Z~ A, S~]]`` by SuperLU,
    least squares where singular.
    """

    def __init__(self, program: ConeProgram, x: np.ndarray, s: np.ndarray, z: np.ndarray):
        from bilevel.sensitivity import degenerate_blocks

        self.layout = layout = program.layout
        P, A = csc(program)
        self.A, self._P = A, P
        self.s, self.z = s, z
        self.sym: SymmetricSystem | None = None
        self._factor: _Factor | None = None
        sym = None
        if not degenerate_blocks(program, s, z):
            D, P1 = jordan_jacobian(layout, s, z)
            try:
                sym = SymmetricSystem(P, A, D, P1)
            except RuntimeError:  # QDLDL met a zero pivot even regularized: SuperLU on K
                sym = None
        if sym is not None:
            # a singular J (dependent active rows) leaves a random right-hand side
            # inconsistent: iterative refinement then stalls far from it
            rng = np.random.default_rng(0)
            r1, r2 = rng.normal(size=A.shape[1]), rng.normal(size=A.shape[0])
            dx, dw = sym.solve(r1, r2)
            err = max(float(np.abs(P @ dx + A.T @ (sym.E @ dw) - r1).max()),
                      float(np.abs(A @ dx + sym.D @ dw - r2).max()))
            # (against the right-hand side: a regularized inconsistent solve is huge; an
            # ill-conditioned but regular J that misses this only goes to SuperLU)
            if err <= 1e-8 * max(float(np.abs(r1).max()), float(np.abs(r2).max())):
                self.sym = sym
        if self.sym is None:
            self.Zt = arrow(layout, z, 1.0)
            St = arrow(layout, s, 0.0)
            K = sp.block_array([[P, A.T], [-(self.Zt @ A), St]], format="csc")
            self._factor = _Factor(K)
        self.singular = self._factor is not None and self._factor.singular

    @property
    def K(self) -> sp.csc_array:
        """The reduced KKT matrix ``[[P, A'], [-Z~ A, S~]]`` (assembled on demand)."""
        if self._factor is not None:
            return self._factor.M
        Zt = arrow(self.layout, self.z, 1.0)
        return sp.block_array([[self._P, self.A.T], [-(Zt @ self.A),
                                                     arrow(self.layout, self.s, 0.0)]],
                              format="csc")

    def solve_reduced(self, rhs_x: np.ndarray,
                      rhs_b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(dx, dz, ds)`` for ``rhs_x = -dP x - dq - dA'z``, ``rhs_b = db - dA x``."""
        zero = self.layout.zero
        if self.sym is not None:
            dx, dw = self.sym.solve(rhs_x, rhs_b)
            dz, ds = self.sym.E @ dw, self.sym.D @ dw
            ds[zero] = 0.0
            return dx, dz, ds
        n = self.A.shape[1]
        sol = self._factor.solve(np.concatenate([rhs_x, -(self.Zt @ rhs_b)], axis=0))
        dx, dz = sol[:n], sol[n:]
        ds = rhs_b - self.A @ dx
        ds[zero] = 0.0
        return dx, dz, ds

    def adjoint_vectors(self, gx: np.ndarray, gz: np.ndarray,
                        gs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gradients of ``gx'dx + gz'dz + gs'ds`` with respect to ``rhs_x`` and ``rhs_b``
        (``gs`` already 0 on zero-cone rows)."""
        if self.sym is not None:
            return self.sym.solve_transposed(gx, self.sym.E @ gz + self.sym.D @ gs)
        n = self.A.shape[1]
        w = self._factor.solve(np.concatenate([gx - self.A.T @ gs, gz]), trans=True)
        return w[:n], gs - self.Zt @ w[n:]

    def outer_gradients(self, w1: np.ndarray, u: np.ndarray, x: np.ndarray,
                        z: np.ndarray) -> tuple[sp.csc_array, sp.csc_array]:
        """``dP = -(w1 x' + x w1')/2`` and ``dA = -(z w1' + u x')`` on the patterns of P, A."""
        P, A = self._P, self.A
        pr, pc = P.nonzero()
        ar, ac = A.nonzero()
        dP = sp.csc_array((-0.5 * (w1[pr] * x[pc] + x[pr] * w1[pc]), (pr, pc)), shape=P.shape)
        dA = sp.csc_array((-(z[ar] * w1[ac] + u[ar] * x[ac]), (ar, ac)), shape=A.shape)
        return dP, dA


#: A Newton direction from the regularized symmetric system is replaced by the
#: least-squares one only when it misses its equations by more than this multiple of their
#: right-hand side: then it is no Newton direction at all (``J`` singular at a degenerate
#: vertex, QSHIP04L: a miss of 4e6 times). A tighter threshold (1e-6, 1e-3, 0.1 were
#: tried) also replaces directions that, inexact, still lead the polish to the solution
#: (QFORPLAN, LISWET2 were then lost).
NEWTON_SOLVE_TOLERANCE = 1.0
#: Tikhonov weight of the least-squares Newton step, relative to ``max|J|^2``.
LEAST_SQUARES_DAMPING = 1e-12
#: Iterated-Tikhonov sweeps of the least-squares step (towards the minimum-norm solution).
LEAST_SQUARES_SWEEPS = 4


def _least_squares_step(J: sp.csc_array, rhs: np.ndarray) -> np.ndarray | None:
    r"""A damped least-squares solution of ``J d = rhs`` for a singular sparse ``J``.

    Iterated Tikhonov: :math:`d \leftarrow d + (J^\top J + \lambda I)^{-1} J^\top (r - J d)`,
    each solve through the quasi-definite system ``[[I, J], [J', -lambda I]]`` (QDLDL), with
    ``lambda = LEAST_SQUARES_DAMPING max|J|^2``; for a consistent system the sweeps approach
    the minimum-norm solution. None if the factorization fails."""
    N = J.shape[0]
    big = float(abs(J).max()) if J.nnz else 0.0
    if big == 0.0:
        return None
    lam = LEAST_SQUARES_DAMPING * big * big
    upper = sp.block_array([[sp.identity(N, format="csc"), J],
                            [None, -lam * sp.identity(N, format="csc")]], format="csc")
    upper.sort_indices()
    try:
        factor = qdldl.Solver(upper, upper=True)
    except RuntimeError:
        return None
    d = np.zeros(N)
    for _ in range(LEAST_SQUARES_SWEEPS):
        residual = rhs - J @ d
        d = d + factor.solve(np.concatenate([residual, np.zeros(N)]))[N:]
    return d


def _newton_matrix(P, A, D, E) -> sp.csc_array:
    """``J = [[P, A'E], [A, D]]``, the semismooth Newton matrix of refinement."""
    return sp.block_array([[P, A.T @ E], [A, D]], format="csc")


def _miss(P, A, D, E, dx, dw, r1, r2) -> tuple[float, float]:
    """How far ``(dx, dw)`` misses ``J [dx; dw] = [r1; r2]``, and the right-hand side's size."""
    miss = max(float(np.abs(P @ dx + A.T @ (E @ dw) - r1).max(initial=0.0)),
               float(np.abs(A @ dx + D @ dw - r2).max(initial=0.0)))
    scale = max(float(np.abs(r1).max(initial=0.0)), float(np.abs(r2).max(initial=0.0)))
    return miss, scale


def _newton_step(P, A, D, r1, r2, previous):
    """``(dx, dw, system)`` from ``J [dx; dw] = [r1; r2]``.

    After a first step, a chord step: the previous step's factorization preconditions
    iterative refinement against this step's ``M`` (near a solution ``D`` barely changes,
    and a sparse factorization costs more than an interior-point iteration of Clarabel),
    kept when it meets the equations to ``CHORD_TOLERANCE``. Otherwise the symmetric
    system, or SuperLU on ``J`` itself where QDLDL meets a zero pivot even regularized, or
    a damped least-squares step where the symmetric system's solution misses the equations
    (a singular ``J`` at a degenerate vertex, which the regularized solve and its iterative
    refinement cannot handle)."""
    n = P.shape[0]
    try:
        if previous is None:
            system = SymmetricSystem(P, A, D)
        else:
            system = SymmetricSystem(P, A, D, chord=previous)
            dx, dw = system.solve(r1, r2)
            miss, scale = _miss(P, A, D, system.E, dx, dw, r1, r2)
            if miss <= CHORD_TOLERANCE * scale:
                return dx, dw, system
            system.factorize(reuse=previous)  # the M already assembled
    except RuntimeError:
        J = _newton_matrix(P, A, D, D - sp.identity(A.shape[0], format="csc"))
        step = _Factor(J).solve(np.concatenate([r1, r2]))
        return step[:n], step[n:], None
    dx, dw = system.solve(r1, r2)
    E = system.E
    miss, scale = _miss(P, A, D, E, dx, dw, r1, r2)
    if miss > NEWTON_SOLVE_TOLERANCE * scale:
        step = _least_squares_step(_newton_matrix(P, A, D, E), np.concatenate([r1, r2]))
        if step is not None:
            return step[:n], step[n:], system
    return dx, dw, system


def refine(
    program: ConeProgram,
    x: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    *,
    max_steps: int = 10,
    tolerance: float = 1e-13,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, int]:
    """:func:`bilevel.sensitivity.refine` with the symmetric sparse Newton system."""
    from bilevel.sensitivity import semismooth_newton

    layout = program.layout
    P, A = csc(program)
    q, b = np.asarray(program.q, float), np.asarray(program.b, float)
    w = np.asarray(s, float) - np.asarray(z, float)
    w[layout.zero] = -np.asarray(z, float)[layout.zero]
    x = np.asarray(x, float)
    system = None  # the last symmetric system, whose ordering the next step reuses

    def newton_step(D, rd: np.ndarray, rp: np.ndarray) -> np.ndarray:
        nonlocal system
        dx, dw, system = _newton_step(P, A, D, -rd, -rp, system)
        return np.concatenate([dx, dw])

    x, w, proj, best, steps = semismooth_newton(P, q, A, b, layout, x, w, newton_step,
                                                project_with_jacobian, max_steps, tolerance)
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
    """The central-path point ``s o z = kappa e`` by Newton steps in ``(x, w)``.

    ``(s, z)`` is the smoothed split of ``w`` (:func:`bilevel.cone_algebra.
    split_complementary`), so complementarity and interiority hold exactly; Newton steps
    with ``J`` (``D`` its Jacobian) and step halving drive the dual and primal rows to
    ``tolerance``. The same point as the damped Newton of the dense paths, reached
    differently. Returns ``(x, s, z, steps, residual)``.
    """
    from bilevel.sensitivity import RELATIVE_FLOOR, _rows, _scaled_max, kkt_residual

    layout = program.layout
    P, A = csc(program)
    q, b = np.asarray(program.q, float), np.asarray(program.b, float)
    w = np.asarray(s, float) - np.asarray(z, float)
    w[layout.zero] = -np.asarray(z, float)[layout.zero]
    x = np.asarray(x, float)

    def state(x_: np.ndarray, w_: np.ndarray):
        s_, z_ = split_complementary(layout, w_, kappa)
        rd, dd, rp, pd, _ = _rows(P, q, A, b, x_, s_, z_)
        res = max(_scaled_max(rd, dd, RELATIVE_FLOOR), _scaled_max(rp, pd, RELATIVE_FLOOR))
        return res, rd, rp, s_, z_

    best, rd, rp, s, z = state(x, w)
    system = None
    steps = 0
    for steps in range(max_steps):  # noqa: B007 - the count is returned
        if best <= tolerance:
            break
        D, _ = jordan_jacobian(layout, s, z)
        dx, dw, system = _newton_step(P, A, D, -rd, -rp, system)
        for alpha in (1.0, 0.5, 0.25, 0.125, 0.0625):
            trial = state(x + alpha * dx, w + alpha * dw)
            if trial[0] < best:
                break
        else:
            break
        x, w = x + alpha * dx, w + alpha * dw
        best, rd, rp, s, z = trial
    else:
        steps = max_steps
    return x, s, z, steps, kkt_residual(program, x, s, z, kappa)
