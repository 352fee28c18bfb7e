r"""Compiled kernels (numba, ``cache=True``) for dense cone programs.

The same algorithms as the plain numpy code in :mod:`bilevel.sensitivity` and
:mod:`bilevel.cone_algebra`, written as loops over a cone layout given as a small int array
``blocks`` (n_blocks, 3) of rows ``[kind, first row, dim]`` (kind 0 zero, 1 orthant, 2 SOC;
:attr:`bilevel.ConeLayout.blocks`). They allocate little, call no BLAS (so no thread pool is
ever woken for these small solves) and exploit zeros: the LU factorization skips zero
multipliers and zero pivot-row entries, and its triangular solves run over the nonzeros only,
so the block-diagonal cone parts and the banded task programs cost what their nonzeros cost.

Nothing here is public API: :mod:`bilevel.sensitivity` dispatches to these functions for
dense programs (see :func:`bilevel.sensitivity.compiled`). The first call of each kernel
compiles it (seconds, once: the machine code is cached next to this file, or under
``NUMBA_CACHE_DIR`` / the user cache directory when the package directory is not writable).
"""

from __future__ import annotations

import numpy as np
from numba import njit

ZERO, NONNEG, SOC = 0, 1, 2

#: Pivot ratio of the LU factor below which a matrix is treated as singular (the same test
#: as :data:`bilevel.sensitivity.SINGULAR_PIVOT_RATIO`).
SINGULAR_PIVOT_RATIO = 1e-12
EPS = np.finfo(float).eps
#: :data:`bilevel.sensitivity.RESIDUAL_FLOOR`
FLOOR = 1e-8


# --------------------------------------------------------------------------- cone algebra
@njit(cache=True)
def jordan_product(blocks, u, v, out):
    """``out = u o v`` blockwise (0 on zero-cone rows)."""
    for b in range(blocks.shape[0]):
        kind, st, d = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        if kind == ZERO:
            for i in range(st, st + d):
                out[i] = 0.0
        elif kind == NONNEG:
            for i in range(st, st + d):
                out[i] = u[i] * v[i]
        else:
            acc = 0.0
            for i in range(st, st + d):
                acc += u[i] * v[i]
            for i in range(st + 1, st + d):
                out[i] = u[st] * v[i] + v[st] * u[i]
            out[st] = acc


@njit(cache=True)
def cone_identity(blocks, m):
    """The cone identity ``e``: 1 on orthant rows and SOC heads."""
    e = np.zeros(m)
    for b in range(blocks.shape[0]):
        kind, st, d = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        if kind == NONNEG:
            for i in range(st, st + d):
                e[i] = 1.0
        elif kind == SOC:
            e[st] = 1.0
    return e


@njit(cache=True)
def _tail_norm(v, st, d):
    acc = 0.0
    for i in range(st + 1, st + d):
        acc += v[i] * v[i]
    return np.sqrt(acc)


@njit(cache=True)
def min_eigenvalue(blocks, v):
    """Smallest eigenvalue over the cone blocks (``inf`` without cone rows)."""
    out = np.inf
    for b in range(blocks.shape[0]):
        kind, st, d = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        if kind == NONNEG:
            for i in range(st, st + d):
                out = min(out, v[i])
        elif kind == SOC:
            out = min(out, v[st] - _tail_norm(v, st, d))
    return out


@njit(cache=True)
def _first_positive_root(qa, qb, qc):
    """Smallest positive root of ``qa a^2 + 2 qb a + qc`` (inf if none)."""
    if abs(qa) <= 1e-14 * max(max(abs(qb), abs(qc)), 1e-300):
        if qb < 0:
            return -qc / (2 * qb)
        return np.inf
    disc = qb * qb - qa * qc
    if disc < 0:
        return np.inf
    sq = np.sqrt(disc)
    r1 = (-qb - sq) / qa
    r2 = (-qb + sq) / qa
    out = np.inf
    if r1 > 0:
        out = r1
    if r2 > 0:
        out = min(out, r2)
    return out


@njit(cache=True)
def max_step(blocks, v, dv):
    """Largest ``alpha`` with ``v + alpha dv`` in the closed cone (``v`` interior)."""
    alpha = np.inf
    for b in range(blocks.shape[0]):
        kind, st, d = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        if kind == NONNEG:
            for i in range(st, st + d):
                if dv[i] < 0:
                    alpha = min(alpha, -v[i] / dv[i])
        elif kind == SOC:
            qa = dv[st] * dv[st]
            qb = v[st] * dv[st]
            qc = v[st] * v[st]
            ta = 0.0
            tb = 0.0
            tc = 0.0
            for i in range(st + 1, st + d):
                ta += dv[i] * dv[i]
                tb += v[i] * dv[i]
                tc += v[i] * v[i]
            alpha = min(alpha, _first_positive_root(qa - ta, qb - tb, qc - tc))
    return alpha


@njit(cache=True)
def project(blocks, w, proj, jac):
    """``proj = Pi_K(w)`` and, if ``jac.shape[0] > 0``, an element of its Jacobian.

    ``jac`` (m, m) must be zero on entry (only the block-diagonal entries are written).
    Zero-cone rows project to 0.
    """
    want_jac = jac.shape[0] > 0
    for b in range(blocks.shape[0]):
        kind, st, d = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        if kind == ZERO:
            for i in range(st, st + d):
                proj[i] = 0.0
        elif kind == NONNEG:
            for i in range(st, st + d):
                if w[i] > 0:
                    proj[i] = w[i]
                    if want_jac:
                        jac[i, i] = 1.0
                else:
                    proj[i] = 0.0
        else:
            t = w[st]
            nrm = _tail_norm(w, st, d)
            if nrm <= t:
                for i in range(st, st + d):
                    proj[i] = w[i]
                    if want_jac:
                        jac[i, i] = 1.0
            elif nrm <= -t:
                for i in range(st, st + d):
                    proj[i] = 0.0
            else:
                rho = t / nrm
                scale = 0.5 * (nrm + t)
                proj[st] = scale
                for i in range(st + 1, st + d):
                    proj[i] = scale * (w[i] / nrm)
                if want_jac:
                    jac[st, st] = 0.5
                    for i in range(st + 1, st + d):
                        ui = w[i] / nrm
                        jac[st, i] = 0.5 * ui
                        jac[i, st] = 0.5 * ui
                        for j in range(st + 1, st + d):
                            uj = w[j] / nrm
                            jac[i, j] = 0.5 * ((1.0 + rho) * (i == j) - rho * ui * uj)


@njit(cache=True)
def _pos(lam, kappa):
    if kappa == 0.0:
        return max(lam, 0.0)
    return 0.5 * (lam + np.sqrt(lam * lam + 4.0 * kappa))


@njit(cache=True)
def split_complementary(blocks, w, kappa, s, z):
    """``(s, z)`` with ``s - z = w``, ``s o z = kappa e`` per block; zero rows ``s = 0, z = -w``."""
    for b in range(blocks.shape[0]):
        kind, st, d = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        if kind == ZERO:
            for i in range(st, st + d):
                s[i] = 0.0
                z[i] = -w[i]
        elif kind == NONNEG:
            for i in range(st, st + d):
                s[i] = _pos(w[i], kappa)
                z[i] = s[i] - w[i]
        else:
            nrm = _tail_norm(w, st, d)
            lam1, lam2 = w[st] - nrm, w[st] + nrm
            p1, p2 = _pos(lam1, kappa), _pos(lam2, kappa)
            m1, m2 = p1 - lam1, p2 - lam2
            s[st] = 0.5 * (p1 + p2)
            z[st] = 0.5 * (m1 + m2)
            for i in range(st + 1, st + d):
                u = w[i] / nrm if nrm > 0 else (1.0 if i == st + 1 else 0.0)
                s[i] = 0.5 * (p2 - p1) * u
                z[i] = 0.5 * (m2 - m1) * u


# --------------------------------------------------------------------------- residuals
@njit(cache=True)
def _rows(P, q, A, b, x, s, z, rd, dd, rp, pd, px):
    """Dual rows ``rd = Px + q + A'z`` with their scales ``dd = |P||x| + |q| + |A'||z|``,
    primal rows ``rp = Ax + s - b`` with ``pd = |A||x| + |b| + |s|``, raised to
    ``floor max_k |A_ik|`` (see :func:`bilevel.sensitivity.kkt_residual`); ``px = Px``."""
    n, m = P.shape[0], A.shape[0]
    for i in range(n):
        acc = 0.0
        sc = 0.0
        for j in range(n):
            t = P[i, j] * x[j]
            acc += t
            sc += abs(t)
        px[i] = acc
        rd[i] = acc + q[i]
        dd[i] = sc + abs(q[i])
    for i in range(m):
        acc = 0.0
        sc = 0.0
        arow = 0.0
        zi = z[i]
        for j in range(n):
            a = A[i, j]
            t = a * x[j]
            acc += t
            sc += abs(t)
            arow = max(arow, abs(a))
            u = a * zi
            rd[j] += u
            dd[j] += abs(u)
        rp[i] = acc + s[i] - b[i]
        pd[i] = max(sc + abs(b[i]) + abs(s[i]), FLOOR * arow)


@njit(cache=True)
def _scaled_max(r, scale, floor):
    """``max_i |r_i| / max(scale_i, floor max(scale))`` (0 if all scales are 0)."""
    smax = 0.0
    for i in range(scale.shape[0]):
        smax = max(smax, scale[i])
    if smax == 0.0:
        return 0.0
    lo = floor * smax
    out = 0.0
    for i in range(r.shape[0]):
        out = max(out, abs(r[i]) / max(scale[i], lo))
    return out


@njit(cache=True)
def kkt_residual(P, q, A, b, blocks, x, s, z, kappa, floor):
    """The scaled KKT residual of :func:`bilevel.sensitivity.kkt_residual`."""
    n, m = P.shape[0], A.shape[0]
    rd, dd, px = np.empty(n), np.empty(n), np.empty(n)
    rp, pd = np.empty(m), np.empty(m)
    _rows(P, q, A, b, x, s, z, rd, dd, rp, pd, px)
    # zero-cone slacks must vanish: a primal violation
    for bl in range(blocks.shape[0]):
        if blocks[bl, 0] == ZERO:
            for i in range(blocks[bl, 1], blocks[bl, 1] + blocks[bl, 2]):
                rp[i] = abs(rp[i]) + abs(s[i])
    dual = _scaled_max(rd, dd, floor)
    primal = _scaled_max(rp, pd, floor)
    # complementarity against the duality-gap scale
    gap = 0.0
    for i in range(n):
        gap += x[i] * px[i]
    gap = abs(gap)
    qx = 0.0
    for i in range(n):
        qx += q[i] * x[i]
    bz = 0.0
    for i in range(m):
        bz += b[i] * z[i]
    gap += abs(qx) + abs(bz) + kappa
    comp_vec = np.empty(m)
    jordan_product(blocks, s, z, comp_vec)
    cnum = 0.0
    for bl in range(blocks.shape[0]):
        kind, st, d = blocks[bl, 0], blocks[bl, 1], blocks[bl, 2]
        if kind == NONNEG:
            for i in range(st, st + d):
                gap += abs(s[i]) * abs(z[i])
                cnum = max(cnum, abs(comp_vec[i] - kappa))
        elif kind == SOC:
            ns = 0.0
            nz = 0.0
            for i in range(st, st + d):
                ns += s[i] * s[i]
                nz += z[i] * z[i]
            gap += np.sqrt(ns) * np.sqrt(nz)
            cnum = max(cnum, abs(comp_vec[st] - kappa))
            for i in range(st + 1, st + d):
                cnum = max(cnum, abs(comp_vec[i]))
    comp = cnum / gap if cnum > 0 else 0.0
    # cone membership: what projecting s and z onto the cones would change in the rows
    cone = 0.0
    if min(min_eigenvalue(blocks, s), min_eigenvalue(blocks, z)) < 0:
        empty = np.zeros((0, 0))
        ps, pz = np.empty(m), np.empty(m)
        project(blocks, s, ps, empty)
        project(blocks, z, pz, empty)
        ds = np.zeros(m)
        dzt = np.zeros(n)
        for bl in range(blocks.shape[0]):
            if blocks[bl, 0] == ZERO:
                continue
            for i in range(blocks[bl, 1], blocks[bl, 1] + blocks[bl, 2]):
                ds[i] = ps[i] - s[i]
                dz = pz[i] - z[i]
                if dz != 0.0:
                    for j in range(n):
                        dzt[j] += A[i, j] * dz
        cone = max(_scaled_max(ds, pd, floor), _scaled_max(dzt, dd, floor))
    return max(max(dual, primal), max(comp, cone))


# --------------------------------------------------------------------------- LU
@njit(cache=True)
def lu_factor(M):
    """LU with partial pivoting of a copy of ``M`` (LAPACK ``getrf`` conventions).

    Returns ``(lu, piv, info, singular)``: unit-lower ``L`` and ``U`` in ``lu``, row ``k``
    swapped with ``piv[k]`` at step ``k``, ``info = k + 1`` for the first exactly zero pivot
    (0 if none), and ``singular``: ``info != 0`` or ``min |U_kk| <= 1e-12 max |U_kk|``.
    Zero multipliers and zero pivot-row entries are skipped, so sparse matrices (in dense
    storage) cost about their fill.
    """
    N = M.shape[0]
    lu = M.copy()
    piv = np.empty(N, np.int64)
    info = 0
    cols = np.empty(N, np.int64)
    for k in range(N):
        p = k
        big = abs(lu[k, k])
        for i in range(k + 1, N):
            v = abs(lu[i, k])
            if v > big:
                big = v
                p = i
        piv[k] = p
        if big == 0.0:
            if info == 0:
                info = k + 1
            continue
        if p != k:
            for j in range(N):
                t = lu[k, j]
                lu[k, j] = lu[p, j]
                lu[p, j] = t
        inv = 1.0 / lu[k, k]
        nc = 0
        for j in range(k + 1, N):
            if lu[k, j] != 0.0:
                cols[nc] = j
                nc += 1
        dense_row = 2 * nc > N - k - 1
        for i in range(k + 1, N):
            if lu[i, k] == 0.0:
                continue
            l = lu[i, k] * inv
            lu[i, k] = l
            if dense_row:
                for j in range(k + 1, N):
                    lu[i, j] -= l * lu[k, j]
            else:
                for c in range(nc):
                    j = cols[c]
                    lu[i, j] -= l * lu[k, j]
    big = 0.0
    small = np.inf
    for k in range(N):
        v = abs(lu[k, k])
        big = max(big, v)
        small = min(small, v)
    singular = info != 0 or (N > 0 and small <= SINGULAR_PIVOT_RATIO * max(big, 1e-300))
    return lu, piv, info, singular


@njit(cache=True)
def lu_compress(lu):
    """The nonzeros of ``L`` (strictly lower) and ``U`` (strictly upper) by rows, and diag U."""
    N = lu.shape[0]
    nl = 0
    nu = 0
    for i in range(N):
        for j in range(N):
            if lu[i, j] != 0.0:
                if j < i:
                    nl += 1
                elif j > i:
                    nu += 1
    lptr = np.zeros(N + 1, np.int64)
    lidx = np.empty(nl, np.int64)
    lval = np.empty(nl)
    uptr = np.zeros(N + 1, np.int64)
    uidx = np.empty(nu, np.int64)
    uval = np.empty(nu)
    diag = np.empty(N)
    a = 0
    c = 0
    for i in range(N):
        for j in range(N):
            v = lu[i, j]
            if v != 0.0:
                if j < i:
                    lidx[a] = j
                    lval[a] = v
                    a += 1
                elif j > i:
                    uidx[c] = j
                    uval[c] = v
                    c += 1
        diag[i] = lu[i, i]
        lptr[i + 1] = a
        uptr[i + 1] = c
    return lptr, lidx, lval, uptr, uidx, uval, diag


@njit(cache=True)
def lu_solve(factors, piv, rhs, trans):
    """Solve ``M X = rhs`` (``trans``: ``M' X = rhs``) for (N, p) ``rhs``, from
    :func:`lu_factor` / :func:`lu_compress`; returns a new (N, p) array."""
    lptr, lidx, lval, uptr, uidx, uval, diag = factors
    N, p = rhs.shape
    x = rhs.copy()
    if not trans:
        for k in range(N):
            j = piv[k]
            if j != k:
                for c in range(p):
                    t = x[k, c]
                    x[k, c] = x[j, c]
                    x[j, c] = t
        for i in range(N):
            for a in range(lptr[i], lptr[i + 1]):
                j = lidx[a]
                l = lval[a]
                for c in range(p):
                    x[i, c] -= l * x[j, c]
        for i in range(N - 1, -1, -1):
            for a in range(uptr[i], uptr[i + 1]):
                j = uidx[a]
                u = uval[a]
                for c in range(p):
                    x[i, c] -= u * x[j, c]
            inv = 1.0 / diag[i]
            for c in range(p):
                x[i, c] *= inv
    else:
        # M = Pi' L U, so M' = U' L' Pi: solve with U', then L', then undo the swaps
        for i in range(N):
            inv = 1.0 / diag[i]
            for c in range(p):
                x[i, c] *= inv
            for a in range(uptr[i], uptr[i + 1]):
                j = uidx[a]
                u = uval[a]
                for c in range(p):
                    x[j, c] -= u * x[i, c]
        for i in range(N - 1, -1, -1):
            for a in range(lptr[i], lptr[i + 1]):
                j = lidx[a]
                l = lval[a]
                for c in range(p):
                    x[j, c] -= l * x[i, c]
        for k in range(N - 1, -1, -1):
            j = piv[k]
            if j != k:
                for c in range(p):
                    t = x[k, c]
                    x[k, c] = x[j, c]
                    x[j, c] = t
    return x


@njit(cache=True)
def lstsq(M, rhs, trans):
    """Minimum-norm least-squares solution (LAPACK ``gelsd``, numpy's default cutoff)."""
    N = M.shape[0]
    Mt = np.ascontiguousarray(M.T) if trans else M
    return np.linalg.lstsq(Mt, rhs, rcond=EPS * N)[0]


# --------------------------------------------------------------------------- KKT system
@njit(cache=True)
def arrow_times(blocks, v, X, zero_rows_identity):
    """``Arw(v) X`` for (m, p) ``X``; zero-cone rows give ``X`` (``zero_rows_identity``) or 0."""
    m, p = X.shape
    out = np.zeros((m, p))
    for b in range(blocks.shape[0]):
        kind, st, d = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        if kind == ZERO:
            if zero_rows_identity:
                for i in range(st, st + d):
                    for c in range(p):
                        out[i, c] = X[i, c]
        elif kind == NONNEG:
            for i in range(st, st + d):
                for c in range(p):
                    out[i, c] = v[i] * X[i, c]
        else:
            for c in range(p):
                acc = 0.0
                for i in range(st, st + d):
                    acc += v[i] * X[i, c]
                out[st, c] = acc
            for i in range(st + 1, st + d):
                for c in range(p):
                    out[i, c] = v[i] * X[st, c] + v[st] * X[i, c]
    return out


@njit(cache=True)
def kkt_matrix(P, A, blocks, s, z):
    """``K = [[P, A'], [-Z~ A, S~]]`` (see :mod:`bilevel.sensitivity`)."""
    n, m = P.shape[0], A.shape[0]
    K = np.zeros((n + m, n + m))
    for i in range(n):
        for j in range(n):
            K[i, j] = P[i, j]
    for i in range(m):
        for j in range(n):
            K[j, n + i] = A[i, j]
    ZA = arrow_times(blocks, z, A, True)
    for i in range(m):
        for j in range(n):
            K[n + i, j] = -ZA[i, j]
    for b in range(blocks.shape[0]):
        kind, st, d = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        if kind == NONNEG:
            for i in range(st, st + d):
                K[n + i, n + i] = s[i]
        elif kind == SOC:
            for i in range(st, st + d):
                K[n + i, n + i] = s[st]
            for i in range(st + 1, st + d):
                K[n + st, n + i] = s[i]
                K[n + i, n + st] = s[i]
    return K


@njit(cache=True)
def kkt_factor(P, A, blocks, s, z):
    """``K`` and its LU factors: ``(K, factors, piv, singular)``."""
    K = kkt_matrix(P, A, blocks, s, z)
    lu, piv, _, singular = lu_factor(K)
    return K, lu_compress(lu), piv, singular


@njit(cache=True)
def kkt_solve(K, factors, piv, singular, rhs, trans):
    """``K X = rhs`` (``K' X = rhs``): LU, or least squares where ``K`` is singular."""
    if singular:
        return lstsq(K, rhs, trans)
    return lu_solve(factors, piv, rhs, trans)


@njit(cache=True)
def solve_reduced(K, factors, piv, singular, A, blocks, z, rhs_x, rhs_b):
    """``(dx, dz, ds)`` for ``rhs_x = -dP x - dq - dA'z`` and ``rhs_b = db - dA x`` (2-D)."""
    n, m = A.shape[1], A.shape[0]
    p = rhs_x.shape[1]
    rhs = np.empty((n + m, p))
    rhs[:n] = rhs_x
    rhs[n:] = -arrow_times(blocks, z, rhs_b, True)
    sol = kkt_solve(K, factors, piv, singular, rhs, False)
    dx = np.ascontiguousarray(sol[:n])
    dz = np.ascontiguousarray(sol[n:])
    ds = rhs_b.copy()
    for i in range(m):
        for j in range(n):
            a = A[i, j]
            if a != 0.0:
                for c in range(p):
                    ds[i, c] -= a * dx[j, c]
    for b in range(blocks.shape[0]):
        if blocks[b, 0] == ZERO:
            for i in range(blocks[b, 1], blocks[b, 1] + blocks[b, 2]):
                for c in range(p):
                    ds[i, c] = 0.0
    return dx, dz, ds


@njit(cache=True)
def contract(p, n, m, x, z, dP_r, dP_c, dP_k, dP_v, dq, dA_r, dA_c, dA_k, dA_v, db):
    """``rhs_x = -dP x - dq - dA'z``, ``rhs_b = db - dA x`` from COO directions (dq, db
    dense (n, p), (m, p); pass (0, 0) arrays for absent ones)."""
    rhs_x = np.zeros((n, p))
    rhs_b = np.zeros((m, p))
    if dq.shape[0] > 0:
        for i in range(n):
            for c in range(p):
                rhs_x[i, c] = -dq[i, c]
    if db.shape[0] > 0:
        for i in range(m):
            for c in range(p):
                rhs_b[i, c] = db[i, c]
    for e in range(dP_r.shape[0]):
        rhs_x[dP_r[e], dP_k[e]] += -dP_v[e] * x[dP_c[e]]
    for e in range(dA_r.shape[0]):
        r, c, k, v = dA_r[e], dA_c[e], dA_k[e], dA_v[e]
        rhs_x[c, k] += -v * z[r]
        rhs_b[r, k] += -v * x[c]
    return rhs_x, rhs_b


# --------------------------------------------------------------------------- refinement
@njit(cache=True)
def _refine_residual(P, q, A, b, blocks, x, w, proj, jac, floor):
    """Residual of ``s = Pi(w), z = Pi(w) - w`` (dual and primal rows only)."""
    n, m = P.shape[0], A.shape[0]
    jac[:, :] = 0.0
    project(blocks, w, proj, jac)
    zz = proj - w
    rd, dd, px = np.empty(n), np.empty(n), np.empty(n)
    rp, pd = np.empty(m), np.empty(m)
    _rows(P, q, A, b, x, proj, zz, rd, dd, rp, pd, px)
    res = max(_scaled_max(rd, dd, floor), _scaled_max(rp, pd, floor))
    return res, rd, rp


@njit(cache=True)
def refine(P, q, A, b, blocks, x, s, z, max_steps, tolerance, floor):
    """Semismooth Newton polish of :func:`bilevel.sensitivity.refine`: ``(x, s, z, res, steps)``."""
    n, m = P.shape[0], A.shape[0]
    x = x.copy()
    w = s - z
    for bl in range(blocks.shape[0]):
        if blocks[bl, 0] == ZERO:
            for i in range(blocks[bl, 1], blocks[bl, 1] + blocks[bl, 2]):
                w[i] = -z[i]
    proj = np.empty(m)
    jac = np.zeros((m, m))
    best, rd, rp = _refine_residual(P, q, A, b, blocks, x, w, proj, jac, floor)
    steps = 0
    J = np.zeros((n + m, n + m))
    for i in range(m):
        for j in range(n):
            J[n + i, j] = A[i, j]
    F = np.empty((n + m, 1))
    proj_t = np.empty(m)
    jac_t = np.zeros((m, m))
    alphas = (1.0, 0.5, 0.25, 0.125, 0.0625)
    for _ in range(max_steps):
        if best <= tolerance:
            break
        for i in range(n):
            for j in range(n):
                J[i, j] = P[i, j]
        # A'(D - I) blockwise (D is block diagonal), and D
        for i in range(n):
            for j in range(m):
                J[i, n + j] = 0.0
        for bl in range(blocks.shape[0]):
            st, d = blocks[bl, 1], blocks[bl, 2]
            for k in range(st, st + d):
                for r in range(st, st + d):
                    dk = jac[r, k] - (1.0 if r == k else 0.0)
                    if dk != 0.0:
                        for i in range(n):
                            J[i, n + k] += A[r, i] * dk
                for r in range(st, st + d):
                    J[n + r, n + k] = jac[r, k]
        for i in range(n):
            F[i, 0] = -rd[i]
        for i in range(m):
            F[n + i, 0] = -rp[i]
        lu, piv, info, _ = lu_factor(J)
        if info == 0:
            step = lu_solve(lu_compress(lu), piv, F, False)
        else:
            step = lstsq(J, F, False)
        accepted = False
        x_new = np.empty(n)
        w_new = np.empty(m)
        trial = np.inf
        rd_t = rd
        rp_t = rp
        for alpha in alphas:
            for i in range(n):
                x_new[i] = x[i] + alpha * step[i, 0]
            for i in range(m):
                w_new[i] = w[i] + alpha * step[n + i, 0]
            trial, rd_t, rp_t = _refine_residual(P, q, A, b, blocks, x_new, w_new, proj_t,
                                                 jac_t, floor)
            if trial < best:
                accepted = True
                break
        if not accepted:
            break
        x[:] = x_new
        w[:] = w_new
        best, rd, rp = trial, rd_t, rp_t
        proj[:] = proj_t
        jac[:, :] = jac_t
        steps += 1
    return x, proj.copy(), proj - w, best, steps


# --------------------------------------------------------------------------- central path
@njit(cache=True)
def _newton(P, q, A, b, blocks, x, s, z, kappa, identity):
    """One Newton direction on the KKT conditions at complementarity ``kappa``."""
    n, m = P.shape[0], A.shape[0]
    r1 = q.copy()
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += P[i, j] * x[j]
        r1[i] += acc
    r2 = s - b
    for i in range(m):
        acc = 0.0
        zi = z[i]
        for j in range(n):
            acc += A[i, j] * x[j]
            r1[j] += A[i, j] * zi
        r2[i] += acc
    r3 = np.empty(m)
    jordan_product(blocks, s, z, r3)
    for i in range(m):
        r3[i] -= kappa * identity[i]
    for bl in range(blocks.shape[0]):
        if blocks[bl, 0] == ZERO:
            for i in range(blocks[bl, 1], blocks[bl, 1] + blocks[bl, 2]):
                r3[i] = s[i]
    K, factors, piv, singular = kkt_factor(P, A, blocks, s, z)
    zr2 = arrow_times(blocks, z, r2.reshape(m, 1), True)
    rhs = np.empty((n + m, 1))
    for i in range(n):
        rhs[i, 0] = -r1[i]
    for i in range(m):
        rhs[n + i, 0] = -r3[i] + zr2[i, 0]
    sol = kkt_solve(K, factors, piv, singular, rhs, False)
    dx = sol[:n, 0].copy()
    dz = sol[n:, 0].copy()
    ds = -r2
    for i in range(m):
        acc = 0.0
        for j in range(n):
            acc += A[i, j] * dx[j]
        ds[i] -= acc
    return dx, ds, dz


@njit(cache=True)
def central_point(P, q, A, b, blocks, x, s, z, kappa, max_steps, tolerance, floor):
    """Damped Newton to ``s o z = kappa e`` of :func:`bilevel.sensitivity.central_point`:
    ``(x, s, z, steps, residual)``."""
    m = A.shape[0]
    identity = cone_identity(blocks, m)
    s2 = np.empty(m)
    z2 = np.empty(m)
    split_complementary(blocks, s - z, kappa, s2, z2)
    for bl in range(blocks.shape[0]):
        if blocks[bl, 0] == ZERO:
            for i in range(blocks[bl, 1], blocks[bl, 1] + blocks[bl, 2]):
                z2[i] = z[i]
                s2[i] = 0.0
    x = x.copy()
    s, z = s2, z2
    res = kkt_residual(P, q, A, b, blocks, x, s, z, kappa, floor)
    for step in range(max_steps):
        if res <= tolerance:
            return x, s, z, step, res
        dx, ds, dz = _newton(P, q, A, b, blocks, x, s, z, kappa, identity)
        alpha = min(1.0, min(0.99 * max_step(blocks, s, ds), 0.99 * max_step(blocks, z, dz)))
        x = x + alpha * dx
        s = s + alpha * ds
        z = z + alpha * dz
        for bl in range(blocks.shape[0]):
            if blocks[bl, 0] == ZERO:
                for i in range(blocks[bl, 1], blocks[bl, 1] + blocks[bl, 2]):
                    s[i] = 0.0
        res = kkt_residual(P, q, A, b, blocks, x, s, z, kappa, floor)
    return x, s, z, max_steps, res
