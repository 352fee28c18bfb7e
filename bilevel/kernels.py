r"""Compiled kernels (numba, ``cache=True``) for dense cone programs.

The same algorithms as the plain numpy code in :mod:`bilevel.sensitivity` and
:mod:`bilevel.cone_algebra`, written as loops over a cone layout given as a small int array
``blocks`` (n_blocks, 3) of rows ``[kind, first row, dim]`` (kind 0 zero, 1 orthant, 2 SOC;
:attr:`bilevel.ConeLayout.blocks`). They allocate little, call no BLAS (so no thread pool is
ever woken for these small solves) and exploit zeros: above :data:`DENSE_LU_MAX` rows the LU
factorization (left-looking, partial pivoting, in a fill-reducing column order computed once
per structure) and its triangular solves run over the nonzeros only, so the block-diagonal
cone parts and the banded task programs cost what their nonzeros cost; below it a dense
elimination with the same pivots is cheaper than that bookkeeping. Some kernels fuse a whole
step of the hot path (:func:`coulomb_fixed_point`, :func:`central_derivative`): one call
from Python instead of several, at the price of a longer first compilation
(:mod:`bilevel.warmup` compiles them in parallel before a study's runs).

Nothing here is public API: :mod:`bilevel.sensitivity` dispatches to these functions for
dense programs (see :func:`bilevel.sensitivity.compiled`). The first call of each kernel
compiles it (seconds, once: the machine code is cached next to this file, or under
``NUMBA_CACHE_DIR`` / the user cache directory when the package directory is not writable).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, objmode

ZERO, NONNEG, SOC = 0, 1, 2

#: Pivot ratio of the LU factor below which a matrix is treated as singular (the same test
#: as :data:`bilevel.sensitivity.SINGULAR_PIVOT_RATIO`).
SINGULAR_PIVOT_RATIO = 1e-12
EPS = float(np.finfo(float).eps)
SQRT_HALF = math.sqrt(0.5)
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
def _grow(idx, val, need):
    """``(idx, val)`` with room for ``need`` entries (doubling)."""
    if need <= idx.shape[0]:
        return idx, val
    size = max(need, 2 * idx.shape[0])
    idx2 = np.empty(size, np.int64)
    val2 = np.empty(size)
    idx2[: idx.shape[0]] = idx
    val2[: val.shape[0]] = val
    return idx2, val2


@njit(cache=True)
def _reach(ap, ai, col, lp, li, pinv, mark, stamp, xi, stack, pstack):
    """Rows reachable from the nonzeros of column ``col`` in the graph of ``L`` (depth
    first), in topological order in ``xi[top:]``; returns ``top``."""
    N = pinv.shape[0]
    top = N
    for e in range(ap[col], ap[col + 1]):
        start = ai[e]
        if mark[start] == stamp:
            continue
        head = 0
        stack[0] = start
        while head >= 0:
            j = stack[head]
            jl = pinv[j]
            if mark[j] != stamp:
                mark[j] = stamp
                pstack[head] = lp[jl] + 1 if jl >= 0 else 0
            done = True
            end = lp[jl + 1] if jl >= 0 else 0
            for q in range(pstack[head], end):
                i = li[q]
                if mark[i] == stamp:
                    continue
                pstack[head] = q + 1
                head += 1
                stack[head] = i
                done = False
                break
            if done:
                head -= 1
                top -= 1
                xi[top] = j
    return top


@njit(cache=True)
def _power_of_two(v):
    """The power of two nearest to ``v > 0`` in the log sense (1 for 0)."""
    if v <= 0.0:
        return 1.0
    mantissa, exponent = math.frexp(v)  # v = mantissa 2^exponent, mantissa in [0.5, 1)
    return math.ldexp(1.0, exponent if mantissa >= SQRT_HALF else exponent - 1)


@njit(cache=True)
def equilibration(ap, ai, ax, N):
    """Row scales ``r`` (to largest magnitude about 1), then column scales ``c`` of the
    row-scaled CSC matrix, as powers of two: ``R M C`` is ``M`` equilibrated exactly."""
    rmax = np.zeros(N)
    for j in range(N):
        for e in range(ap[j], ap[j + 1]):
            rmax[ai[e]] = max(rmax[ai[e]], abs(ax[e]))
    rs = np.empty(N)
    for i in range(N):
        rs[i] = 1.0 / _power_of_two(rmax[i])
    cs = np.empty(N)
    for j in range(N):
        cmax = 0.0
        for e in range(ap[j], ap[j + 1]):
            cmax = max(cmax, abs(ax[e]) * rs[ai[e]])
        cs[j] = 1.0 / _power_of_two(cmax)
    return rs, cs


#: Up to this many rows :func:`lu_factor` eliminates densely (right-looking, no graph
#: search): for the small KKT matrices of the box tasks that is several times faster than
#: the sparse elimination, whose bookkeeping dominates at that size.
DENSE_LU_MAX = 24


@njit(cache=True)
def _dense_lu_factor(M, col_order):
    """:func:`lu_factor` by dense right-looking elimination, the same equilibration, pivot
    rule and factor format (zeros of ``L`` and ``U`` are not stored)."""
    N = M.shape[0]
    rs = np.empty(N)
    for i in range(N):
        rmax = 0.0
        for j in range(N):
            rmax = max(rmax, abs(M[i, j]))
        rs[i] = 1.0 / _power_of_two(rmax)
    cs = np.empty(N)
    for j in range(N):
        cmax = 0.0
        for i in range(N):
            cmax = max(cmax, abs(M[i, j]) * rs[i])
        cs[j] = 1.0 / _power_of_two(cmax)
    W = np.empty((N, N))  # row p: the row now at position p; column k: col_order[k]
    for i in range(N):
        for k in range(N):
            col = col_order[k]
            W[i, k] = M[i, col] * rs[i] * cs[col]
    row_at = np.arange(N)  # the original row at position p
    position = np.arange(N)  # the position of original row i
    info = 0
    big = 0.0
    small = np.inf
    for k in range(N):
        ipos = -1
        amax = -1.0
        for p in range(k, N):
            v = abs(W[p, k])
            if v > amax:
                amax = v
                ipos = p
        if ipos < 0 or amax <= 0.0:
            info = k + 1
            break
        diag = position[col_order[k]]  # the diagonal row wins ties, as in the sparse LU
        if diag >= k and abs(W[diag, k]) >= amax:
            ipos = diag
        if ipos != k:
            for j in range(N):
                W[k, j], W[ipos, j] = W[ipos, j], W[k, j]
            ra, rb = row_at[k], row_at[ipos]
            row_at[k], row_at[ipos] = rb, ra
            position[rb], position[ra] = k, ipos
        pivot = W[k, k]
        inv = 1.0 / pivot
        for p in range(k + 1, N):
            f = W[p, k]
            if f != 0.0:
                f *= inv
                W[p, k] = f
                for j in range(k + 1, N):
                    W[p, j] -= f * W[k, j]
        v = abs(pivot)
        big = max(big, v)
        small = min(small, v)
    pinv = np.empty(N, np.int64)
    for p in range(N):
        pinv[row_at[p]] = p
    lnz = 0
    unz = 0
    for k in range(N):
        for p in range(N):
            if p > k and W[p, k] != 0.0:
                lnz += 1
            elif p < k and W[p, k] != 0.0:
                unz += 1
    lp = np.zeros(N + 1, np.int64)
    up = np.zeros(N + 1, np.int64)
    li = np.empty(lnz + N, np.int64)
    lx = np.empty(lnz + N)
    ui = np.empty(unz + N, np.int64)
    ux = np.empty(unz + N)
    lnz = 0
    unz = 0
    for k in range(N):
        lp[k] = lnz
        up[k] = unz
        li[lnz] = k
        lx[lnz] = 1.0
        lnz += 1
        for p in range(k + 1, N):
            if W[p, k] != 0.0:
                li[lnz] = p
                lx[lnz] = W[p, k]
                lnz += 1
        for p in range(k):
            if W[p, k] != 0.0:
                ui[unz] = p
                ux[unz] = W[p, k]
                unz += 1
        ui[unz] = k
        ux[unz] = W[k, k]
        unz += 1
    lp[N] = lnz
    up[N] = unz
    singular = info != 0 or (N > 0 and small <= SINGULAR_PIVOT_RATIO * max(big, 1e-300))
    factors = (pinv, col_order, lp, li, lx, up, ui, ux, rs, cs)
    return factors, info, singular


@njit(cache=True)
def lu_factor(M, col_order):
    """Sparse LU with partial pivoting of dense-stored ``M``, columns taken in ``col_order``.

    Left-looking (Gilbert-Peierls): column ``c_k = col_order[k]`` is solved against the
    ``L`` computed so far, over the rows it reaches only, and the entry of largest
    magnitude among rows not yet pivotal becomes the pivot (the diagonal ``M[c_k, c_k]`` on
    ties, as the order is symmetric). The cost is that of the nonzeros and their fill; a
    fill-reducing order keeps it low, and never changes the pivot rule.

    The matrix is equilibrated first (:func:`equilibration`: ``R M C``, exact powers of
    two), so that pivots are chosen and the singularity test is made independently of how
    rows and variables are scaled. Returns ``(factors, info, singular)``: ``factors =
    (pinv, col_order, lp, li, lx, up, ui, ux, r, c)`` with ``pinv[i]`` the step at which row
    ``i`` was pivotal, ``L`` unit lower (CSC in pivot order, diagonal first) and ``U`` upper
    (CSC, diagonal last) such that ``(R M C)[pinv^-1][:, col_order] = L U``; ``info = k + 1``
    if step ``k`` found no nonzero pivot (the factorization stops there; 0 if none) and
    ``singular``: ``info != 0`` or ``min |U_kk| <= 1e-12 max |U_kk|``.

    Up to :data:`DENSE_LU_MAX` rows the same factorization is computed densely
    (:func:`_dense_lu_factor`: same equilibration, pivot rule and format; the updates are
    summed in another order, so the factors agree to rounding, not bit for bit).
    """
    if M.shape[0] <= DENSE_LU_MAX:
        return _dense_lu_factor(M, col_order)
    return _sparse_lu_factor(M, col_order)


@njit(cache=True)
def _sparse_lu_factor(M, col_order):
    """:func:`lu_factor` by sparse left-looking elimination."""
    N = M.shape[0]
    # CSC of M, by rows (M is row-major)
    ap = np.zeros(N + 1, np.int64)
    for i in range(N):
        for j in range(N):
            if M[i, j] != 0.0:
                ap[j + 1] += 1
    for j in range(N):
        ap[j + 1] += ap[j]
    ai = np.empty(ap[N], np.int64)
    ax = np.empty(ap[N])
    fill = ap[:N].copy()
    for i in range(N):
        for j in range(N):
            v = M[i, j]
            if v != 0.0:
                e = fill[j]
                ai[e] = i
                ax[e] = v
                fill[j] = e + 1
    # equilibrate: rows, then columns, to largest magnitude 1 (powers of two, so exact)
    rs, cs = equilibration(ap, ai, ax, N)
    for j in range(N):
        for e in range(ap[j], ap[j + 1]):
            ax[e] *= rs[ai[e]] * cs[j]
    cap = 4 * ap[N] + N
    lp = np.zeros(N + 1, np.int64)
    up = np.zeros(N + 1, np.int64)
    li = np.empty(cap, np.int64)
    lx = np.empty(cap)
    ui = np.empty(cap, np.int64)
    ux = np.empty(cap)
    pinv = np.full(N, -1, np.int64)
    x = np.zeros(N)
    xi = np.empty(N, np.int64)
    stack = np.empty(N, np.int64)
    pstack = np.empty(N, np.int64)
    mark = np.full(N, -1, np.int64)
    lnz = 0
    unz = 0
    info = 0
    big = 0.0
    small = np.inf
    for k in range(N):
        col = col_order[k]
        lp[k] = lnz
        up[k] = unz
        li, lx = _grow(li, lx, lnz + N)
        ui, ux = _grow(ui, ux, unz + N)
        top = _reach(ap, ai, col, lp, li, pinv, mark, k, xi, stack, pstack)
        for e in range(ap[col], ap[col + 1]):
            x[ai[e]] = ax[e]
        for q in range(top, N):
            j = xi[q]
            jl = pinv[j]
            if jl < 0:
                continue
            xj = x[j]  # L has a unit diagonal
            for e in range(lp[jl] + 1, lp[jl + 1]):
                x[li[e]] -= lx[e] * xj
        ipiv = -1
        amax = -1.0
        for q in range(top, N):
            i = xi[q]
            if pinv[i] < 0:
                v = abs(x[i])
                if v > amax:
                    amax = v
                    ipiv = i
            else:
                ui[unz] = pinv[i]
                ux[unz] = x[i]
                unz += 1
        if ipiv < 0 or amax <= 0.0:
            info = k + 1
            break
        if pinv[col] < 0 and abs(x[col]) >= amax:
            ipiv = col
        pivot = x[ipiv]
        ui[unz] = k
        ux[unz] = pivot
        unz += 1
        pinv[ipiv] = k
        li[lnz] = ipiv
        lx[lnz] = 1.0
        lnz += 1
        for q in range(top, N):
            i = xi[q]
            if pinv[i] < 0:
                li[lnz] = i
                lx[lnz] = x[i] / pivot
                lnz += 1
            x[i] = 0.0
        v = abs(pivot)
        big = max(big, v)
        small = min(small, v)
    lp[N] = lnz
    up[N] = unz
    if info == 0:
        for e in range(lnz):
            li[e] = pinv[li[e]]
    singular = info != 0 or (N > 0 and small <= SINGULAR_PIVOT_RATIO * max(big, 1e-300))
    factors = (pinv, col_order, lp, li[:lnz].copy(), lx[:lnz].copy(), up, ui[:unz].copy(),
               ux[:unz].copy(), rs, cs)
    return factors, info, singular


@njit(cache=True)
def lu_solve(factors, rhs, trans):
    """Solve ``M X = rhs`` (``trans``: ``M' X = rhs``) for (N, p) ``rhs`` from
    :func:`lu_factor` (nonsingular); returns a new (N, p) array."""
    pinv, cols, lp, li, lx, up, ui, ux, rs, cs = factors
    N, p = rhs.shape
    y = np.empty((N, p))
    out = np.empty((N, p))
    if not trans:
        # M x = b  <=>  (R M C) (C^-1 x) = R b
        for i in range(N):
            k = pinv[i]
            for c in range(p):
                y[k, c] = rs[i] * rhs[i, c]
        for j in range(N):  # L y = P b
            for e in range(lp[j] + 1, lp[j + 1]):
                r = li[e]
                v = lx[e]
                for c in range(p):
                    y[r, c] -= v * y[j, c]
        for j in range(N - 1, -1, -1):  # U w = y
            inv = 1.0 / ux[up[j + 1] - 1]
            for c in range(p):
                y[j, c] *= inv
            for e in range(up[j], up[j + 1] - 1):
                r = ui[e]
                v = ux[e]
                for c in range(p):
                    y[r, c] -= v * y[j, c]
        for k in range(N):
            col = cols[k]
            for c in range(p):
                out[col, c] = cs[col] * y[k, c]
        return out
    # M' x = b  <=>  (R M C)' (R^-1 x) = C b, and R M C = P' L U Q': U' v = Q' C b,
    # L' t = v, x = R P' t
    for k in range(N):
        col = cols[k]
        for c in range(p):
            y[k, c] = cs[col] * rhs[col, c]
    for j in range(N):
        for e in range(up[j], up[j + 1] - 1):
            r = ui[e]
            v = ux[e]
            for c in range(p):
                y[j, c] -= v * y[r, c]
        inv = 1.0 / ux[up[j + 1] - 1]
        for c in range(p):
            y[j, c] *= inv
    for j in range(N - 1, -1, -1):
        for e in range(lp[j] + 1, lp[j + 1]):
            r = li[e]
            v = lx[e]
            for c in range(p):
                y[j, c] -= v * y[r, c]
    for i in range(N):
        k = pinv[i]
        for c in range(p):
            out[i, c] = rs[i] * y[k, c]
    return out


@njit(cache=True)
def minimum_degree_order(pattern):
    """A fill-reducing elimination order of the symmetric pattern ``pattern | pattern'``
    (minimum degree on the elimination graph; ties by index)."""
    N = pattern.shape[0]
    adj = np.zeros((N, N), np.bool_)
    for i in range(N):
        for j in range(N):
            if i != j and (pattern[i, j] or pattern[j, i]):
                adj[i, j] = True
    degree = np.zeros(N, np.int64)
    for i in range(N):
        for j in range(N):
            if adj[i, j]:
                degree[i] += 1
    alive = np.ones(N, np.bool_)
    order = np.empty(N, np.int64)
    nbrs = np.empty(N, np.int64)
    for k in range(N):
        v = -1
        best = N + 1
        for i in range(N):
            if alive[i] and degree[i] < best:
                best = degree[i]
                v = i
        order[k] = v
        alive[v] = False
        nn = 0
        for j in range(N):
            if adj[v, j] and alive[j]:
                nbrs[nn] = j
                nn += 1
        for a in range(nn):
            i = nbrs[a]
            adj[i, v] = False
            for b in range(nn):
                j = nbrs[b]
                if i != j and not adj[i, j]:
                    adj[i, j] = True
            d = 0
            for j in range(N):
                if adj[i, j] and alive[j]:
                    d += 1
            degree[i] = d
    return order


@njit(cache=True)
def kkt_pattern(P, A, blocks):
    """Nonzero pattern of ``K`` (and of the refinement Jacobian) with whole cone blocks."""
    n, m = P.shape[0], A.shape[0]
    pat = np.zeros((n + m, n + m), np.bool_)
    for i in range(n):
        for j in range(n):
            pat[i, j] = P[i, j] != 0.0
    for b in range(blocks.shape[0]):
        kind, st, d = blocks[b, 0], blocks[b, 1], blocks[b, 2]
        for i in range(st, st + d):
            # rows coupled by the arrow matrices: the whole block for SOC, else row i alone
            lo, hi = (st, st + d) if kind == SOC else (i, i + 1)
            for r in range(lo, hi):
                pat[n + i, n + r] = True
                for j in range(n):
                    if A[r, j] != 0.0:
                        pat[n + i, j] = True
                        pat[j, n + i] = True
    return pat


@njit(cache=True)
def lstsq(M, rhs, trans):
    """Minimum-norm least-squares solution: numpy's ``lstsq`` (LAPACK ``gelsd``, default
    cutoff), called back in object mode. It is only reached at singular matrices, and
    numba's own ``np.linalg.lstsq`` would add tens of seconds to the first compilation."""
    Mt = np.ascontiguousarray(M.T) if trans else M
    with objmode(out="float64[:, :]"):
        out = _numpy_lstsq(Mt, rhs)
    return out


def _numpy_lstsq(M, rhs):
    from bilevel.sensitivity import single_threaded_blas

    with single_threaded_blas():
        return np.ascontiguousarray(np.linalg.lstsq(M, rhs, rcond=None)[0])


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
def kkt_factor(P, A, blocks, s, z, order, degeneracy_tolerance):
    """``K`` and its LU factors (columns in ``order``): ``(K, factors, singular, fill)``;
    with ``degeneracy_tolerance >= 0`` ``singular`` is also True at a point that is not
    strictly complementary (:func:`not_strictly_complementary`); ``fill``: the factors'
    nonzeros."""
    K = kkt_matrix(P, A, blocks, s, z)
    factors, _, singular = lu_factor(K, order)
    if (not singular and degeneracy_tolerance >= 0
            and not_strictly_complementary(blocks, s, z, degeneracy_tolerance)):
        singular = True
    return K, factors, singular, factors[3].shape[0] + factors[6].shape[0]


@njit(cache=True)
def not_strictly_complementary(blocks, s, z, tolerance):
    """Some cone block has ``s + z`` within ``tolerance * max(|s|_inf, |z|_inf)`` of the
    boundary (:func:`bilevel.sensitivity.degenerate_blocks`)."""
    scale = 1e-300
    for i in range(s.shape[0]):
        scale = max(scale, abs(s[i]), abs(z[i]))
    return min_eigenvalue(blocks, s + z) <= tolerance * scale


@njit(cache=True)
def kkt_solve(K, factors, singular, rhs, trans):
    """``K X = rhs`` (``K' X = rhs``): LU, or least squares where ``K`` is singular."""
    if singular:
        return lstsq(K, rhs, trans)
    return lu_solve(factors, rhs, trans)


@njit(cache=True)
def solve_reduced(K, factors, singular, A, blocks, z, rhs_x, rhs_b):
    """``(dx, dz, ds)`` for ``rhs_x = -dP x - dq - dA'z`` and ``rhs_b = db - dA x`` (2-D)."""
    n, m = A.shape[1], A.shape[0]
    p = rhs_x.shape[1]
    rhs = np.empty((n + m, p))
    rhs[:n] = rhs_x
    rhs[n:] = -arrow_times(blocks, z, rhs_b, True)
    sol = kkt_solve(K, factors, singular, rhs, False)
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
def refine(P, q, A, b, blocks, x, s, z, max_steps, tolerance, floor, order):
    """Semismooth Newton polish of :func:`bilevel.sensitivity.refine`:
    ``(x, s, z, residual, steps, objective, fill)`` (``fill``: the largest LU factor, in
    nonzeros, which tells the caller whether its column order still fits)."""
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
    fill = 0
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
            kind, st, d = blocks[bl, 0], blocks[bl, 1], blocks[bl, 2]
            for k in range(st, st + d):
                # D couples the rows of an SOC block; elsewhere it is diagonal
                lo, hi = (st, st + d) if kind == SOC else (k, k + 1)
                for r in range(lo, hi):
                    dk = jac[r, k] - (1.0 if r == k else 0.0)
                    if dk != 0.0:
                        for i in range(n):
                            J[i, n + k] += A[r, i] * dk
                    J[n + r, n + k] = jac[r, k]
        for i in range(n):
            F[i, 0] = -rd[i]
        for i in range(m):
            F[n + i, 0] = -rp[i]
        factors, info, _ = lu_factor(J, order)
        fill = max(fill, factors[3].shape[0] + factors[6].shape[0])
        if info == 0:
            step = lu_solve(factors, F, False)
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
    objective = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += P[i, j] * x[j]
        objective += x[i] * (0.5 * acc + q[i])
    return x, proj.copy(), proj - w, best, steps, objective, fill


# --------------------------------------------------------------------------- central path
@njit(cache=True)
def _newton(P, q, A, b, blocks, x, s, z, kappa, identity, order):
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
    K, factors, singular, fill = kkt_factor(P, A, blocks, s, z, order, -1.0)
    zr2 = arrow_times(blocks, z, r2.reshape(m, 1), True)
    rhs = np.empty((n + m, 1))
    for i in range(n):
        rhs[i, 0] = -r1[i]
    for i in range(m):
        rhs[n + i, 0] = -r3[i] + zr2[i, 0]
    sol = kkt_solve(K, factors, singular, rhs, False)
    dx = sol[:n, 0].copy()
    dz = sol[n:, 0].copy()
    ds = -r2
    for i in range(m):
        acc = 0.0
        for j in range(n):
            acc += A[i, j] * dx[j]
        ds[i] -= acc
    return dx, ds, dz, fill


@njit(cache=True)
def central_point(P, q, A, b, blocks, x, s, z, kappa, max_steps, tolerance, floor, order):
    """Damped Newton to ``s o z = kappa e`` of :func:`bilevel.sensitivity.central_point`:
    ``(x, s, z, steps, residual, fill)``."""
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
    fill = 0
    for step in range(max_steps):
        if res <= tolerance:
            return x, s, z, step, res, fill
        dx, ds, dz, f = _newton(P, q, A, b, blocks, x, s, z, kappa, identity, order)
        fill = max(fill, f)
        alpha = min(1.0, min(0.99 * max_step(blocks, s, ds), 0.99 * max_step(blocks, z, dz)))
        x = x + alpha * dx
        s = s + alpha * ds
        z = z + alpha * dz
        for bl in range(blocks.shape[0]):
            if blocks[bl, 0] == ZERO:
                for i in range(blocks[bl, 1], blocks[bl, 1] + blocks[bl, 2]):
                    s[i] = 0.0
        res = kkt_residual(P, q, A, b, blocks, x, s, z, kappa, floor)
    return x, s, z, max_steps, res, fill


# --------------------------------------------------------------------------- Coulomb
@njit(cache=True)
def _anitescu_shift(Jt, cols, v, mu, stick_speed, nq, derivatives):
    """``c`` (2N,): ``mu |J_t,i v|`` on both rows of each point, its derivative over ``v``
    (2N, nq; 0-sized without ``derivatives``), as
    :func:`contact_models.base.anitescu_coulomb_shift` with the rows placed in ``v``, and
    the tangential velocities ``J_t,i v`` (N,)."""
    N, k = Jt.shape
    shift = np.empty(2 * N)
    w_t = np.zeros(N)
    d_velocity = np.zeros((2 * N if derivatives else 0, nq))
    for i in range(N):
        for a in range(k):
            w_t[i] += Jt[i, a] * v[cols[i, a]]
        shift[2 * i] = shift[2 * i + 1] = mu * abs(w_t[i])
        if derivatives and abs(w_t[i]) > stick_speed:
            sign = 1.0 if w_t[i] > 0 else -1.0
            for a in range(k):
                d_velocity[2 * i, cols[i, a]] = mu * sign * Jt[i, a]
                d_velocity[2 * i + 1, cols[i, a]] = mu * sign * Jt[i, a]
    return shift, d_velocity, w_t


@njit(cache=True)
def coulomb_fixed_point(P, q, A, b0, blocks, order, row0, nq, Jt, cols, mu, stick_speed, x, s,
                        z, shift, max_programs, tolerance, warm_steps, refine_tolerance, floor,
                        kkt_tolerance, degeneracy_tolerance):
    """Coulomb's fixed point for Anitescu's polyhedral contact rows (two per point from row
    ``row0``, shifted by ``c_i = mu |J_t,i v|``, ``v = x[:nq]``), every program solved by
    the semismooth Newton polish (:func:`refine`) from the solution of the program before
    it, the first from ``(x, s, z)``: the loop of
    :meth:`bilevel.OptimizationDynamics._coulomb_fixed_point` (Newton on the shift, the
    plain update after a step that did not help).

    Returns ``(x, s, z, residual, shift, programs, status, objective)``: ``status`` 0
    converged (the shift moved by at most ``tolerance``), 1 a program's polish missed
    ``kkt_tolerance`` in ``warm_steps`` steps, 2 no convergence in ``max_programs``, 3 a
    singular Newton system on the shift; on 1-3 the caller takes the general path.
    """
    n, m = P.shape[0], A.shape[0]
    r = 2 * Jt.shape[0]
    b = b0.copy()
    for j in range(r):
        b[row0 + j] += shift[j]
    x, s, z, residual, _, objective, _ = refine(P, q, A, b, blocks, x, s, z, warm_steps,
                                                refine_tolerance, floor, order)
    programs = 1
    if not residual <= kkt_tolerance:
        return x, s, z, residual, shift, programs, 1, objective
    best = np.inf
    identity = np.arange(r)
    for _ in range(max_programs):
        new, d_velocity, _ = _anitescu_shift(Jt, cols, x, mu, stick_speed, nq, True)
        update = new - shift
        size = 0.0
        for j in range(r):
            size = max(size, abs(update[j]))
        if size <= tolerance:
            return x, s, z, residual, shift, programs, 0, objective
        if size < best:
            K, factors, singular, _ = kkt_factor(P, A, blocks, s, z, order,
                                                 degeneracy_tolerance)
            rhs_x = np.zeros((n, r))
            rhs_b = np.zeros((m, r))
            for j in range(r):
                rhs_b[row0 + j, j] = 1.0
            dx, _, _ = solve_reduced(K, factors, singular, A, blocks, z, rhs_x, rhs_b)
            jac = np.zeros((r, r))
            for a in range(r):
                for c in range(r):
                    acc = 0.0
                    for j in range(nq):
                        acc += d_velocity[a, j] * dx[j, c]
                    jac[a, c] = acc - (1.0 if a == c else 0.0)
            jac_factors, _, jac_singular = lu_factor(jac, identity)
            if jac_singular:
                return x, s, z, residual, shift, programs, 3, objective
            rhs = np.empty((r, 1))
            rhs[:, 0] = update
            step = lu_solve(jac_factors, rhs, False)
            for j in range(r):
                update[j] = -step[j, 0]
        best = min(best, size)
        shift = np.maximum(shift + update, 0.0)
        b = b0.copy()
        for j in range(r):
            b[row0 + j] += shift[j]
        x, s, z, residual, _, objective, _ = refine(P, q, A, b, blocks, x, s, z,
                                                    warm_steps, refine_tolerance, floor, order)
        programs += 1
        if not residual <= kkt_tolerance:
            return x, s, z, residual, shift, programs, 1, objective
    return x, s, z, residual, shift, programs, 2, objective


@njit(cache=True)
def anitescu_shift_derivatives(Jt, dJt, cols, v, mu, stick_speed, nq):
    """The Coulomb shift of :func:`_anitescu_shift` and its derivatives over ``v`` and over
    ``q`` (both (2N, nq)), the latter through ``d J_t / d q`` (``dJt[i, a, b]``: of
    ``Jt[i, a]`` along ``q[cols[i, b]]``), as
    :func:`contact_models.base.anitescu_coulomb_shift` with the rows placed in ``q``."""
    N, k = Jt.shape
    shift, d_velocity, w_t = _anitescu_shift(Jt, cols, v, mu, stick_speed, nq, True)
    d_config = np.zeros((2 * N, nq))
    for i in range(N):
        if abs(w_t[i]) > stick_speed:
            sign = 1.0 if w_t[i] > 0 else -1.0
            for b in range(k):
                acc = 0.0
                for a in range(k):
                    acc += dJt[i, a, b] * v[cols[i, a]]
                d_config[2 * i, cols[i, b]] = mu * sign * acc
                d_config[2 * i + 1, cols[i, b]] = mu * sign * acc
    return shift, d_velocity, d_config


@njit(cache=True)
def dense_solve(M, R):
    """``R <- M^{-1} R`` in place by LU with partial pivoting (``M`` is overwritten);
    False, with ``R`` undefined, if a pivot is exactly zero."""
    n = M.shape[0]
    c = R.shape[1]
    for k in range(n):
        piv = k
        big = abs(M[k, k])
        for i in range(k + 1, n):
            if abs(M[i, k]) > big:
                big = abs(M[i, k])
                piv = i
        if big == 0.0:
            return False
        if piv != k:
            for j in range(n):
                M[k, j], M[piv, j] = M[piv, j], M[k, j]
            for j in range(c):
                R[k, j], R[piv, j] = R[piv, j], R[k, j]
        inv = 1.0 / M[k, k]
        for i in range(k + 1, n):
            f = M[i, k] * inv
            if f != 0.0:
                M[i, k] = f
                for j in range(k + 1, n):
                    M[i, j] -= f * M[k, j]
                for j in range(c):
                    R[i, j] -= f * R[k, j]
    for k in range(n - 1, -1, -1):  # row by row, so the inner loops run along rows of R
        for p in range(k + 1, n):
            mkp = M[k, p]
            if mkp != 0.0:
                for j in range(c):
                    R[k, j] -= mkp * R[p, j]
        pivot = M[k, k]
        for j in range(c):
            R[k, j] /= pivot
    return True


@njit(cache=True)
def coulomb_chain(K, factors, singular, A, blocks, z, rhs_x, rhs_b, row0, nq, Jt, dJt, cols, v,
                  mu, stick_speed):
    r"""``dv/dtheta`` (nq, p) through Coulomb's fixed point on polyhedral contact rows:
    :meth:`bilevel.OptimizationDynamics._compiled_chain` in one call.

    The data directions (``rhs_x``, ``rhs_b`` (n, p), (m, p) as for :func:`solve_reduced`)
    and the unit directions of the ``2N`` shifted rows from ``row0`` are solved together on
    the factored ``K``; with the shift's derivatives ``c_v``, ``c_q``
    (:func:`anitescu_shift_derivatives` at ``v``) the chain rule is
    ``(I - S_c c_v) dv = S_theta + S_c [c_q, 0]``. Returns ``(dv, ok)``: ``ok`` False where
    ``I - S_c c_v`` is exactly singular (the caller then takes the numpy chain).
    """
    n, m = A.shape[1], A.shape[0]
    p = rhs_x.shape[1]
    _, d_velocity, d_config = anitescu_shift_derivatives(Jt, dJt, cols, v, mu, stick_speed, nq)
    r = d_velocity.shape[0]
    sliding = False
    for a in range(r):
        for j in range(nq):
            if d_velocity[a, j] != 0.0 or d_config[a, j] != 0.0:
                sliding = True
    if not sliding:  # every point sticks or is apart (or no rows): the shift is constant
        dx, _, _ = solve_reduced(K, factors, singular, A, blocks, z, rhs_x, rhs_b)
        return np.ascontiguousarray(dx[:nq]), True
    both_x = np.zeros((n, p + r))
    both_b = np.zeros((m, p + r))
    for i in range(n):
        for c in range(p):
            both_x[i, c] = rhs_x[i, c]
    for i in range(m):
        for c in range(p):
            both_b[i, c] = rhs_b[i, c]
    for j in range(r):
        both_b[row0 + j, p + j] = 1.0
    dx, _, _ = solve_reduced(K, factors, singular, A, blocks, z, both_x, both_b)
    lhs = np.zeros((nq, nq))
    rhs = np.empty((nq, p))
    for i in range(nq):
        lhs[i, i] = 1.0
        for c in range(p):
            rhs[i, c] = dx[i, c]
        for a in range(r):
            w = dx[i, p + a]
            if w != 0.0:
                for j in range(nq):
                    lhs[i, j] -= w * d_velocity[a, j]
                    rhs[i, j] += w * d_config[a, j]  # the shift depends on q only
    ok = dense_solve(lhs, rhs)
    return rhs, ok


@njit(cache=True)
def central_derivative(P, q, A, b, blocks, order, x, s, z, kappa, max_steps, tolerance, floor,
                       degeneracy_tolerance, p, dP_r, dP_c, dP_k, dP_v, dq, dA_r, dA_c, dA_k,
                       dA_v, db, nq, row0, Jt, dJt, cols, v, mu, stick_speed):
    """The step Jacobian's compiled path in one call: the central-path point at ``kappa``
    (:func:`central_point`; ``kappa = 0``: the point as given), the factored KKT matrix
    there (:func:`kkt_factor`, degeneracy tested), the data directions (:func:`contract`) and
    the fixed point's chain rule on the Coulomb rows ``Jt`` (:func:`coulomb_chain`; with no
    rows, ``Jt`` (0, 0), the program's own ``dx[:nq]``). Returns ``(dv, ok, steps,
    residual, fill_central, fill_kkt)``: ``ok`` as for :func:`coulomb_chain`; ``steps`` and
    ``residual`` of the central point (0 and 0.0 for ``kappa = 0``) for the caller's check.
    """
    n, m = P.shape[0], A.shape[0]
    steps = 0
    residual = 0.0
    fill_central = 0
    if kappa > 0:
        x, s, z, steps, residual, fill_central = central_point(
            P, q, A, b, blocks, x, s, z, kappa, max_steps, tolerance, floor, order)
    K, factors, singular, fill_kkt = kkt_factor(P, A, blocks, s, z, order,
                                                degeneracy_tolerance)
    rhs_x, rhs_b = contract(p, n, m, x, z, dP_r, dP_c, dP_k, dP_v, dq, dA_r, dA_c, dA_k,
                            dA_v, db)
    dv, ok = coulomb_chain(K, factors, singular, A, blocks, z, rhs_x, rhs_b, row0, nq, Jt, dJt,
                           cols, v, mu, stick_speed)
    return dv, ok, steps, residual, fill_central, fill_kkt
