r"""Jordan-algebra operations on products of zero, orthant and second-order cones.

For a second-order-cone block :math:`v = (v_0, \bar v)` the Jordan product and the arrow
matrix are

.. math::

    u \circ v = (u^\top v,\; u_0 \bar v + v_0 \bar u), \qquad
    \operatorname{Arw}(v) = \begin{bmatrix} v_0 & \bar v^\top \\ \bar v & v_0 I \end{bmatrix},

so that :math:`u \circ v = \operatorname{Arw}(u) v`. On the orthant both reduce to the
elementwise product. The spectral decomposition
:math:`v = \lambda_1 c_1 + \lambda_2 c_2` with :math:`\lambda_{1,2} = v_0 \mp \|\bar v\|`,
:math:`c_{1,2} = \tfrac12 (1, \mp \bar v / \|\bar v\|)` lets scalar functions act on
blocks: :func:`split_complementary` maps ``w = s - z`` to the unique pair on the central
path ``s o z = kappa e`` with ``s - z = w``. Zero-cone rows are left out of everything here
(their slack is 0 and their dual is free); callers handle them.
"""

from __future__ import annotations

import numpy as np

from bilevel.cone_program import ConeLayout


def jordan_product(layout: ConeLayout, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``u o v`` blockwise; 0 on zero-cone rows."""
    out = np.zeros(layout.m)
    nn = layout.nonneg
    out[nn] = u[nn] * v[nn]
    for idx in layout.soc.values():
        ub, vb = u[idx], v[idx]
        out[idx[:, 0]] = np.einsum("ij,ij->i", ub, vb)
        out[idx[:, 1:]] = ub[:, :1] * vb[:, 1:] + vb[:, :1] * ub[:, 1:]
    return out


def arrow(layout: ConeLayout, v: np.ndarray) -> np.ndarray:
    """Dense (m, m) block-diagonal arrow matrix ``Arw(v)``; zero rows/cols on zero cones."""
    out = np.zeros((layout.m, layout.m))
    out[layout.arrow_rows, layout.arrow_cols] = v[layout.arrow_src]
    return out


def _spectral(vb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues (lam1 <= lam2) and unit direction of SOC blocks ``vb`` (n_blocks, d)."""
    tail = vb[:, 1:]
    norm = np.linalg.norm(tail, axis=1)
    direction = np.zeros_like(tail)
    nz = norm > 0
    direction[nz] = tail[nz] / norm[nz, None]
    direction[~nz, 0] = 1.0  # any unit vector: both eigenvalues coincide
    return vb[:, 0] - norm, vb[:, 0] + norm, direction


def _from_spectral(lam1: np.ndarray, lam2: np.ndarray, direction: np.ndarray) -> np.ndarray:
    head = 0.5 * (lam1 + lam2)
    tail = 0.5 * (lam2 - lam1)[:, None] * direction
    return np.concatenate([head[:, None], tail], axis=1)


def split_complementary(
    layout: ConeLayout, w: np.ndarray, kappa: float
) -> tuple[np.ndarray, np.ndarray]:
    r"""The pair ``(s, z)`` with ``s - z = w`` and ``s o z = kappa e`` on each cone block.

    Eigenvalue-wise :math:`s = (\lambda + \sqrt{\lambda^2 + 4\kappa})/2`,
    :math:`z = s - \lambda`; for ``kappa = 0`` this is the Moreau decomposition
    ``s = Pi_K(w)``, ``z = Pi_K(-w)``. Zero-cone rows get ``s = 0, z = -w``.
    """
    s = np.zeros(layout.m)
    z = -np.asarray(w, dtype=float).copy()

    def pos(lam: np.ndarray) -> np.ndarray:
        if kappa == 0.0:
            return np.maximum(lam, 0.0)
        return 0.5 * (lam + np.sqrt(lam * lam + 4.0 * kappa))

    nn = layout.nonneg
    s[nn] = pos(w[nn])
    z[nn] = s[nn] - w[nn]
    for idx in layout.soc.values():
        lam1, lam2, direction = _spectral(w[idx])
        p1, p2 = pos(lam1), pos(lam2)
        s[idx] = _from_spectral(p1, p2, direction)
        z[idx] = _from_spectral(p1 - lam1, p2 - lam2, direction)
    return s, z


def min_eigenvalue(layout: ConeLayout, v: np.ndarray, scalar: bool = False):
    """Smallest eigenvalue per cone row group (orthant entries, then SOC blocks).

    With ``scalar=True`` the minimum over all of them (``inf`` if there are no cone rows).
    """
    parts = [v[layout.nonneg]]
    for idx in layout.soc.values():
        vb = v[idx]
        parts.append(vb[:, 0] - np.sqrt(np.einsum("ij,ij->i", vb[:, 1:], vb[:, 1:])))
    eig = np.concatenate(parts)
    if scalar:
        return float(eig.min()) if eig.size else np.inf
    return eig


def max_step(layout: ConeLayout, v: np.ndarray, dv: np.ndarray) -> float:
    """Largest ``alpha`` with ``v + alpha dv`` in the closed cone (``v`` interior), inf if none."""
    alpha = np.inf
    nn = layout.nonneg
    neg = dv[nn] < 0
    if np.any(neg):
        alpha = min(alpha, float(np.min(-v[nn][neg] / dv[nn][neg])))
    for idx in layout.soc.values():
        vb, db = v[idx], dv[idx]
        # det(v + a dv) = qa a^2 + 2 qb a + qc, with qc > 0 for interior v; the first
        # positive root is where v + a dv leaves the cone
        qa = db[:, 0] ** 2 - np.einsum("ij,ij->i", db[:, 1:], db[:, 1:])
        qb = vb[:, 0] * db[:, 0] - np.einsum("ij,ij->i", vb[:, 1:], db[:, 1:])
        qc = vb[:, 0] ** 2 - np.einsum("ij,ij->i", vb[:, 1:], vb[:, 1:])
        alpha = min(alpha, float(np.min(_first_positive_roots(qa, qb, qc))))
    return alpha


def _first_positive_roots(qa: np.ndarray, qb: np.ndarray, qc: np.ndarray) -> np.ndarray:
    """Smallest positive root of ``qa a^2 + 2 qb a + qc`` per entry (inf if none)."""
    out = np.full(qa.shape, np.inf)
    linear = np.abs(qa) <= 1e-14 * np.maximum(np.maximum(np.abs(qb), np.abs(qc)), 1e-300)
    lin_root = linear & (qb < 0)
    out[lin_root] = -qc[lin_root] / (2 * qb[lin_root])
    disc = qb * qb - qa * qc
    quad = ~linear & (disc >= 0)
    if np.any(quad):
        sq = np.sqrt(disc[quad])
        r1 = (-qb[quad] - sq) / qa[quad]
        r2 = (-qb[quad] + sq) / qa[quad]
        r1 = np.where(r1 > 0, r1, np.inf)
        r2 = np.where(r2 > 0, r2, np.inf)
        out[quad] = np.minimum(r1, r2)
    return out


def soc_projection_blocks(wb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projections (k, d) and Jacobian blocks (k, d, d) of ``k`` points ``wb`` (k, d) onto
    SOC(d), by the cases of :func:`project_with_jacobian`."""
    d = wb.shape[1]
    t, tail = wb[:, 0], wb[:, 1:]
    nrm = np.sqrt(np.einsum("ij,ij->i", tail, tail))
    inside = nrm <= t
    polar = ~inside & (nrm <= -t)
    mid = ~inside & ~polar
    blocks = np.zeros((wb.shape[0], d, d))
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
    return pb, blocks


def project_with_jacobian(layout: ConeLayout, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""Projection :math:`\Pi_{\mathcal K}(w)` and an element of its (B-)Jacobian.

    Zero-cone rows project to 0 (Jacobian 0); orthant rows to ``max(w, 0)``; an SOC block
    with :math:`\|\bar w\| \le w_0` to itself (I), with :math:`\|\bar w\| \le -w_0` to 0, and
    otherwise to :math:`\tfrac12 (1 + w_0/\|\bar w\|)(\|\bar w\|, \bar w)` with Jacobian
    :math:`\tfrac12 \begin{bmatrix} 1 & u^\top \\ u & (1 + \rho) I - \rho u u^\top \end{bmatrix}`,
    :math:`u = \bar w / \|\bar w\|`, :math:`\rho = w_0 / \|\bar w\|`.
    """
    m = layout.m
    proj = np.zeros(m)
    jac = np.zeros((m, m))
    nn = layout.nonneg
    pos = w[nn] > 0
    proj[nn] = np.where(pos, w[nn], 0.0)
    jac[nn, nn] = pos.astype(float)
    for idx in layout.soc.values():
        proj[idx], blocks = soc_projection_blocks(w[idx])
        jac[idx[:, :, None], idx[:, None, :]] = blocks
    return proj, jac
