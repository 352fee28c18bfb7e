r"""Compiled kernels (numba, ``cache=True``) of the built-in pushing physics.

The same formulas as the plain numpy reference code (:func:`bilevel.tasks.geometry.
square_geometry`, :func:`contact_models.base.anitescu_rows`, :meth:`contact_models.FDLC.
coupling` and the tasks' assembly), written as loops so that one step's program or its data
derivatives cost one call: the numpy code spends ~200 us per step in small array operations,
these a few. Tasks use them for the built-in contact models (point, FDLC: Anitescu rows and
a chain of springs) and fall back to the numpy code for any other model; the tests check
that both agree to 1e-12. The first call of each kernel compiles it once; the machine code
is cached next to this file (or in numba's user cache directory when that is not writable).

Conventions are those of the numpy code: point ``i``'s local coordinates are
``[c_x, c_y, theta, p_x, p_y]`` (translating object) or ``[theta, p_x, p_y]``; link ``e``
joins points ``e`` and ``e + 1`` over the pusher coordinates ``2e .. 2e + 3``.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def square_geometry(cx, cy, theta, points, half, radius, translating, derivatives):
    """Geometry of the points against the square: ``phi, Jn, Jt, dphi, dJn, dJt``.

    Local coordinates as in :func:`bilevel.tasks.geometry.square_geometry`; without
    ``derivatives`` the last three are empty (0-sized) arrays.
    """
    N = points.shape[0]
    k = 5 if translating else 3
    th = 2 if translating else 0
    px = 3 if translating else 1
    c, s = np.cos(theta), np.sin(theta)
    phi = np.empty(N)
    Jn = np.zeros((N, k))
    Jt = np.zeros((N, k))
    kd = k if derivatives else 0
    dphi = np.zeros((N if derivatives else 0, kd))
    dJn = np.zeros((N if derivatives else 0, kd, kd))
    dJt = np.zeros((N if derivatives else 0, kd, kd))
    for i in range(N):
        d0, d1 = points[i, 0] - cx, points[i, 1] - cy
        pb0, pb1 = c * d0 + s * d1, -s * d0 + c * d1  # R^T d
        g0, g1 = abs(pb0) - half, abs(pb1) - half
        dnb00 = dnb01 = dnb11 = 0.0
        if g0 > 0.0 and g1 > 0.0:  # corner region
            e0 = pb0 - np.sign(pb0) * half
            e1 = pb1 - np.sign(pb1) * half
            dist = np.hypot(e0, e1)
            nb0, nb1 = e0 / dist, e1 / dist
            sd = dist
            dnb00 = (1.0 - nb0 * nb0) / dist
            dnb01 = (-nb0 * nb1) / dist
            dnb11 = (1.0 - nb1 * nb1) / dist
        elif g1 > g0:
            nb0, nb1 = 0.0, (1.0 if pb1 >= 0 else -1.0)
            sd = g1
        else:
            nb0, nb1 = (1.0 if pb0 >= 0 else -1.0), 0.0
            sd = g0
        phi[i] = sd - radius
        n0, n1 = c * nb0 - s * nb1, s * nb0 + c * nb1  # R nb
        t0, t1 = -n1, n0  # J n
        a_n = -(d0 * n1 - d1 * n0)
        a_t = -(d0 * t1 - d1 * t0) + phi[i] + radius
        Jn[i, th], Jt[i, th] = a_n, a_t
        Jn[i, px], Jn[i, px + 1] = n0, n1
        Jt[i, px], Jt[i, px + 1] = t0, t1
        if translating:
            Jn[i, 0], Jn[i, 1] = -n0, -n1
            Jt[i, 0], Jt[i, 1] = -t0, -t1
        if not derivatives:
            continue
        # dn/dp = R dnb R^T; dn/dtheta = J n + R dnb (-J pb)
        # R dnb: rows a, cols b
        rd00 = c * dnb00 - s * dnb01
        rd01 = c * dnb01 - s * dnb11
        rd10 = s * dnb00 + c * dnb01
        rd11 = s * dnb01 + c * dnb11
        dnp00 = rd00 * c - rd01 * s
        dnp01 = rd00 * s + rd01 * c
        dnp10 = rd10 * c - rd11 * s
        dnp11 = rd10 * s + rd11 * c
        mjp0, mjp1 = pb1, -pb0  # -J pb
        dnt0 = t0 + (rd00 * mjp0 + rd01 * mjp1)
        dnt1 = t1 + (rd10 * mjp0 + rd11 * mjp1)
        # dt = J dn
        dtp00, dtp01 = -dnp10, -dnp11
        dtp10, dtp11 = dnp00, dnp01
        dtt0, dtt1 = -dnt1, dnt0
        jd0, jd1 = -d1, d0  # J d
        dxn_p0 = -t0 + (dnp00 * jd0 + dnp10 * jd1)
        dxn_p1 = -t1 + (dnp01 * jd0 + dnp11 * jd1)
        dxt_p0 = n0 + (dtp00 * jd0 + dtp10 * jd1)
        dxt_p1 = n1 + (dtp01 * jd0 + dtp11 * jd1)
        dxn_th = jd0 * dnt0 + jd1 * dnt1
        dxt_th = jd0 * dtt0 + jd1 * dtt1
        dphi[i, th] = a_n
        dphi[i, px], dphi[i, px + 1] = n0, n1
        dJn[i, th, th] = -dxn_th
        dJt[i, th, th] = -dxt_th + a_n
        dJn[i, th, px], dJn[i, th, px + 1] = -dxn_p0, -dxn_p1
        dJt[i, th, px], dJt[i, th, px + 1] = -dxt_p0 + n0, -dxt_p1 + n1
        dJn[i, px, th], dJn[i, px + 1, th] = dnt0, dnt1
        dJt[i, px, th], dJt[i, px + 1, th] = dtt0, dtt1
        dJn[i, px, px], dJn[i, px, px + 1] = dnp00, dnp01
        dJn[i, px + 1, px], dJn[i, px + 1, px + 1] = dnp10, dnp11
        dJt[i, px, px], dJt[i, px, px + 1] = dtp00, dtp01
        dJt[i, px + 1, px], dJt[i, px + 1, px + 1] = dtp10, dtp11
        if translating:
            dphi[i, 0], dphi[i, 1] = -n0, -n1
            for a in range(k):  # rows depend on d = p - c: d/dc = -d/dp
                dJn[i, a, 0], dJn[i, a, 1] = -dJn[i, a, px], -dJn[i, a, px + 1]
                dJt[i, a, 0], dJt[i, a, 1] = -dJt[i, a, px], -dJt[i, a, px + 1]
            for b in range(k):  # the object-velocity entries are -n, -t
                dJn[i, 0, b], dJn[i, 1, b] = -dJn[i, px, b], -dJn[i, px + 1, b]
                dJt[i, 0, b], dJt[i, 1, b] = -dJt[i, px, b], -dJt[i, px + 1, b]
    return phi, Jn, Jt, dphi, dJn, dJt


@njit(cache=True)
def anitescu_rows(phi, Jn, Jt, dphi, dJn, dJt, h, mu, derivatives):
    """Rows ``phi/h + (Jn +- mu Jt) v >= 0`` and their derivatives (two per point)."""
    N, k = Jn.shape
    G = np.empty((2 * N, k))
    g = np.empty(2 * N)
    kd = k if derivatives else 0
    dG = np.empty((2 * N if derivatives else 0, kd, kd))
    dg = np.empty((2 * N if derivatives else 0, kd))
    for i in range(N):
        g[2 * i] = phi[i] / h
        g[2 * i + 1] = phi[i] / h
        for a in range(k):
            G[2 * i, a] = Jn[i, a] + mu * Jt[i, a]
            G[2 * i + 1, a] = Jn[i, a] - mu * Jt[i, a]
        if derivatives:
            for a in range(k):
                dg[2 * i, a] = dphi[i, a] / h
                dg[2 * i + 1, a] = dphi[i, a] / h
                for b in range(k):
                    dG[2 * i, a, b] = dJn[i, a, b] + mu * dJt[i, a, b]
                    dG[2 * i + 1, a, b] = dJn[i, a, b] - mu * dJt[i, a, b]
    return G, g, dG, dg


@njit(cache=True)
def chain_springs(points, h, stiffness, damping, rest_length, derivatives):
    """FDLC's links ``(e, e + 1)``: ``H (E, 4, 4), f (E, 4), dH (E, 4, 4, 4), df (E, 4, 4)``.

    Returns ``ok = False`` (and zeros) when two neighbouring points coincide.
    """
    E = points.shape[0] - 1
    H = np.zeros((E, 4, 4))
    f = np.zeros((E, 4))
    Ed = E if derivatives else 0
    dH = np.zeros((Ed, 4, 4, 4))
    df = np.zeros((Ed, 4, 4))
    alpha = stiffness * h * h + damping * h
    D = np.empty(4)
    dD = np.empty((4, 4))
    for e in range(E):
        r0 = points[e + 1, 0] - points[e, 0]
        r1 = points[e + 1, 1] - points[e, 1]
        length = np.hypot(r0, r1)
        if length <= 1e-12:
            return False, H, f, dH, df
        n0, n1 = r0 / length, r1 / length
        D[0], D[1], D[2], D[3] = -n0, -n1, n0, n1
        stretch = stiffness * (length - rest_length)
        for a in range(4):
            f[e, a] = -stretch * D[a]
            for b in range(4):
                H[e, a, b] = alpha * (D[a] * D[b])
        if not derivatives:
            continue
        dn00 = (1.0 - n0 * n0) / length
        dn01 = (-n0 * n1) / length
        dn11 = (1.0 - n1 * n1) / length
        # dD = S dn S^T with S = [-I; I]
        for a in range(4):
            sa = -1.0 if a < 2 else 1.0
            ia = a % 2
            for b in range(4):
                sb = -1.0 if b < 2 else 1.0
                ib = b % 2
                dnij = dn00 if (ia == 0 and ib == 0) else (dn11 if (ia == 1 and ib == 1)
                                                          else dn01)
                dD[a, b] = sa * sb * dnij
        for a in range(4):
            for b in range(4):
                df[e, a, b] = -stiffness * (D[a] * D[b]) - stretch * dD[a, b]
                for kk in range(4):
                    dH[e, a, b, kk] = alpha * (dD[a, kk] * D[b] + D[a] * dD[b, kk])
    return True, H, f, dH, df


@njit(cache=True)
def box_rotation_program(q, v_prev, u, inertia, point_mass, h, tau_limit, viscous_coef,
                         half, radius, mu, n_links, stiffness, damping, rest_length,
                         n, m, sigma, viscous):
    """The box-rotation step's ``P, q, A, b`` (dense), ``ok`` (False: points coincide) and
    the contact geometry ``phi, Jn, Jt`` it was built from (:func:`square_geometry`).

    Variables ``[v (1 + 2N), sigma, (a)]``; rows ``[friction (2), contact (2N)]``.
    """
    nq = q.shape[0]
    N = (nq - 1) // 2
    points = q[1:].reshape(N, 2)
    phi, Jn, Jt, dphi, dJn, dJt = square_geometry(0.0, 0.0, q[0], points, half, radius,
                                                  False, False)
    G, g, dG, dg = anitescu_rows(phi, Jn, Jt, dphi, dJn, dJt, h, mu, False)
    P = np.zeros((n, n))
    qv = np.zeros(n)
    A = np.zeros((m, n))
    b = np.zeros(m)
    Hc = np.zeros((nq - 1, nq - 1))
    fc = np.zeros(nq - 1)
    ok = True
    if n_links > 0:
        ok, H, f, dH, df = chain_springs(points, h, stiffness, damping, rest_length, False)
        for e in range(n_links):
            for a in range(4):
                fc[2 * e + a] += f[e, a]
                for c in range(4):
                    Hc[2 * e + a, 2 * e + c] += H[e, a, c]
    P[0, 0] = inertia
    qv[0] = -(inertia * v_prev[0])
    for j in range(1, nq):
        P[j, j] = point_mass[(j - 1) // 2]
        qv[j] = -(point_mass[(j - 1) // 2] * v_prev[j])
    for i in range(nq - 1):
        for j in range(nq - 1):
            P[1 + i, 1 + j] += Hc[i, j]
        qv[1 + i] -= h * (u[i] + fc[i])
    tau_h = h * tau_limit
    qv[sigma] = tau_h
    A[0, sigma] = -1.0
    A[1, sigma] = -1.0
    A[0, 0] = -1.0
    A[1, 0] = 1.0
    if viscous >= 0:
        P[viscous, viscous] = viscous_coef
        A[0, viscous] = 1.0
        A[1, viscous] = -1.0
    for i in range(N):
        for r in range(2):
            row = 2 + 2 * i + r
            A[row, 0] = -G[2 * i + r, 0]
            A[row, 1 + 2 * i] = -G[2 * i + r, 1]
            A[row, 2 + 2 * i] = -G[2 * i + r, 2]
            b[row] = g[2 * i + r]
    return ok, P, qv, A, b, phi, Jn, Jt


@njit(cache=True)
def box_rotation_derivatives(q, h, mu, half, radius, n_links, stiffness, damping,
                             rest_length, point_mass, inertia, n, m, velocity, nu):
    """Values of the box-rotation step's data derivatives over ``[q, v_prev?, u]``.

    Returns ``dP_vals`` (in the order of the task's ``dP`` index: link, a, b, k),
    ``dq`` (n, p), ``dA_vals`` (row, a, b), ``db`` (m, p).
    """
    nq = q.shape[0]
    N = (nq - 1) // 2
    points = q[1:].reshape(N, 2)
    phi, Jn, Jt, dphi, dJn, dJt = square_geometry(0.0, 0.0, q[0], points, half, radius,
                                                  False, True)
    G, g, dG, dg = anitescu_rows(phi, Jn, Jt, dphi, dJn, dJt, h, mu, True)
    off_u = 2 * nq if velocity else nq
    p = off_u + nu
    dq = np.zeros((n, p))
    db = np.zeros((m, p))
    dP_vals = np.zeros(n_links * 64)
    if n_links > 0:
        ok, H, f, dH, df = chain_springs(points, h, stiffness, damping, rest_length, True)
        idx = 0
        for e in range(n_links):
            for a in range(4):
                for bb in range(4):
                    for kk in range(4):
                        dP_vals[idx] = dH[e, a, bb, kk]
                        idx += 1
            for a in range(4):
                for kk in range(4):
                    dq[1 + 2 * e + a, 1 + 2 * e + kk] -= h * df[e, a, kk]
    if velocity:
        dq[0, nq] = -inertia
        for j in range(1, nq):
            dq[j, nq + j] = -point_mass[(j - 1) // 2]
    for j in range(nu):
        dq[1 + j, off_u + j] = -h
    R = 2 * N
    dA_vals = np.empty(R * 9)
    idx = 0
    for r in range(R):
        i = r // 2
        cols0, cols1, cols2 = 0, 1 + 2 * i, 2 + 2 * i
        for a in range(3):
            for bb in range(3):
                dA_vals[idx] = -dG[r, a, bb]
                idx += 1
        db[2 + r, cols0] += dg[r, 0]
        db[2 + r, cols1] += dg[r, 1]
        db[2 + r, cols2] += dg[r, 2]
    return dP_vals, dq, dA_vals, db


@njit(cache=True)
def box_signed_distance(q, half, radius, derivatives):
    """``phi`` (N,) and dense ``dphi/dq`` (N, nq) of the box-rotation configuration."""
    nq = q.shape[0]
    N = (nq - 1) // 2
    phi, Jn, Jt, dphi, dJn, dJt = square_geometry(0.0, 0.0, q[0], q[1:].reshape(N, 2), half,
                                                  radius, False, derivatives)
    dense = np.zeros((N if derivatives else 0, nq))
    if derivatives:
        for i in range(N):
            dense[i, 0] = dphi[i, 0]
            dense[i, 1 + 2 * i] = dphi[i, 1]
            dense[i, 2 + 2 * i] = dphi[i, 2]
    return phi, dense


@njit(cache=True)
def planar_push_program(q, v_prev, u, masses, h, friction_cost, corners, corner_model, c,
                        eps, block, half, radius, mu, n_links, stiffness, damping,
                        rest_length, n, m):
    """The planar-push step's ``P, q, A, b`` (dense), ``ok`` (False: points coincide) and
    the contact geometry ``phi, Jn, Jt`` it was built from (:func:`square_geometry`).

    Variables ``[v (3 + 2N), t (4 corners or 1)]``; rows ``[friction blocks, contact (2N)]``
    as in :meth:`bilevel.tasks.planar_push.PlanarPush.program`.
    """
    nq = q.shape[0]
    N = (nq - 3) // 2
    points = q[3:].reshape(N, 2)
    phi, Jn, Jt, dphi, dJn, dJt = square_geometry(q[0], q[1], q[2], points, half, radius,
                                                  True, False)
    G, g, dG, dg = anitescu_rows(phi, Jn, Jt, dphi, dJn, dJt, h, mu, False)
    P = np.zeros((n, n))
    qv = np.zeros(n)
    A = np.zeros((m, n))
    b = np.zeros(m)
    ok = True
    for j in range(nq):
        P[j, j] = masses[j]
        qv[j] = -(masses[j] * v_prev[j])
    if n_links > 0:
        ok, H, f, dH, df = chain_springs(points, h, stiffness, damping, rest_length, False)
        for e in range(n_links):
            for a in range(4):
                qv[3 + 2 * e + a] -= h * f[e, a]
                for cc in range(4):
                    P[3 + 2 * e + a, 3 + 2 * e + cc] += H[e, a, cc]
    for i in range(2 * N):
        qv[3 + i] -= h * u[i]
    n_t = n - nq
    for j in range(n_t):
        qv[nq + j] = friction_cost[j]
    ct, st = np.cos(q[2]), np.sin(q[2])
    for j in range(n_t):
        r = j * block
        A[r, nq + j] = -1.0
        if corner_model:
            ax = ct * corners[j, 0] - st * corners[j, 1]
            ay = st * corners[j, 0] + ct * corners[j, 1]
            A[r + 1, 0] = -1.0
            A[r + 1, 2] = ay
            A[r + 2, 1] = -1.0
            A[r + 2, 2] = -ax
            if eps > 0:
                b[r + 3] = eps
        else:
            A[r + 1, 0] = -1.0
            A[r + 2, 1] = -1.0
            A[r + 3, 2] = -c
            if eps > 0:
                b[r + 4] = eps
    off = n_t * block
    for i in range(N):
        for rr in range(2):
            row = off + 2 * i + rr
            src = 2 * i + rr
            A[row, 0] = -G[src, 0]
            A[row, 1] = -G[src, 1]
            A[row, 2] = -G[src, 2]
            A[row, 3 + 2 * i] = -G[src, 3]
            A[row, 4 + 2 * i] = -G[src, 4]
            b[row] = g[src]
    return ok, P, qv, A, b, phi, Jn, Jt


@njit(cache=True)
def planar_push_derivatives(q, h, masses, corners, corner_model, block, half, radius, mu,
                            n_links, stiffness, damping, rest_length, n, m, velocity, nu):
    """Values of the planar-push step's data derivatives over ``[q, v_prev?, u]``.

    Returns ``dP_vals`` (link, a, b, k), ``dq`` (n, p), ``dA_vals`` (the corner entries,
    then contact row, a, b, in the order of the task's ``dA`` index) and ``db`` (m, p).
    """
    nq = q.shape[0]
    N = (nq - 3) // 2
    points = q[3:].reshape(N, 2)
    phi, Jn, Jt, dphi, dJn, dJt = square_geometry(q[0], q[1], q[2], points, half, radius,
                                                  True, True)
    G, g, dG, dg = anitescu_rows(phi, Jn, Jt, dphi, dJn, dJt, h, mu, True)
    off_u = 2 * nq if velocity else nq
    p = off_u + nu
    dq = np.zeros((n, p))
    db = np.zeros((m, p))
    dP_vals = np.zeros(n_links * 64)
    if n_links > 0:
        ok, H, f, dH, df = chain_springs(points, h, stiffness, damping, rest_length, True)
        idx = 0
        for e in range(n_links):
            for a in range(4):
                for bb in range(4):
                    for kk in range(4):
                        dP_vals[idx] = dH[e, a, bb, kk]
                        idx += 1
            for a in range(4):
                for kk in range(4):
                    dq[3 + 2 * e + a, 3 + 2 * e + kk] -= h * df[e, a, kk]
    if velocity:
        for j in range(nq):
            dq[j, nq + j] = -masses[j]
    for j in range(nu):
        dq[3 + j, off_u + j] = -h
    n_corner = 8 if corner_model else 0
    R = 2 * N
    dA_vals = np.empty(n_corner + R * 25)
    idx = 0
    if corner_model:
        ct, st = np.cos(q[2]), np.sin(q[2])
        for j in range(4):
            dA_vals[idx] = ct * corners[j, 0] - st * corners[j, 1]
            dA_vals[idx + 1] = st * corners[j, 0] + ct * corners[j, 1]
            idx += 2
    off = (n - nq) * block
    for r in range(R):
        i = r // 2
        for a in range(5):
            for bb in range(5):
                dA_vals[idx] = -dG[r, a, bb]
                idx += 1
        db[off + r, 0] += dg[r, 0]
        db[off + r, 1] += dg[r, 1]
        db[off + r, 2] += dg[r, 2]
        db[off + r, 3 + 2 * i] += dg[r, 3]
        db[off + r, 4 + 2 * i] += dg[r, 4]
    return dP_vals, dq, dA_vals, db


@njit(cache=True)
def planar_signed_distance(q, half, radius, derivatives):
    """``phi`` (N,) and dense ``dphi/dq`` (N, nq) of the planar-push configuration."""
    nq = q.shape[0]
    N = (nq - 3) // 2
    phi, Jn, Jt, dphi, dJn, dJt = square_geometry(q[0], q[1], q[2], q[3:].reshape(N, 2),
                                                  half, radius, True, derivatives)
    dense = np.zeros((N if derivatives else 0, nq))
    if derivatives:
        for i in range(N):
            dense[i, 0] = dphi[i, 0]
            dense[i, 1] = dphi[i, 1]
            dense[i, 2] = dphi[i, 2]
            dense[i, 3 + 2 * i] = dphi[i, 3]
            dense[i, 4 + 2 * i] = dphi[i, 4]
    return phi, dense
