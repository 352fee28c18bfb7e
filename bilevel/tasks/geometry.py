r"""Contact geometry of pusher points against a square object, in local coordinates.

Square of side ``a``, centre ``c``, yaw ``theta``; pusher points ``p_i`` (world frame) of
radius ``r_p``. With ``d = p - c`` and ``p_b = R(theta)^T d`` in the box frame, the closest
boundary point, outward normal ``n_b`` and signed distance ``sd`` of the square are: face
region (one coordinate outside the square) ``n_b`` = the face normal; corner region
``n_b = (p_b - corner)/|p_b - corner|``; inside, the nearest face. Then
``phi = sd - r_p``, ``n = R n_b``, ``t = J n`` (``J`` = rotation by +90 degrees, i.e.
``zhat x``). The velocity of the point relative to the box's material point
``w = p - (phi + r_p) n`` under it, for box velocity ``(v_c, omega)``, is

.. math::

    J_n v = n^\top (v_i - v_c) - \omega\,(d \times n), \qquad
    J_t v = t^\top (v_i - v_c) - \omega\,(d \times t) + \omega\,(\phi + r_p).

A point's local coordinates are ``[c_x, c_y, theta, p_x, p_y]`` for an object that
translates (``translating=True``) and ``[theta, p_x, p_y]`` for one that only yaws about
the origin (the box-rotation task); the task supplies their indices in its configuration.
"""

from __future__ import annotations

import numpy as np

from contact_models.base import PointGeometry

J90 = np.array([[0.0, -1.0], [1.0, 0.0]])  # zhat x (.)


def rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z-component of a x b for (..., 2) arrays."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def square_closest(pb: np.ndarray, half: float):
    """Signed distance, outward normal and d(normal)/d(pb) of points ``pb`` (N, 2).

    The face of largest ``|pb_k| - half`` is the outside face in a face region and the
    nearest face inside; in a corner region (both coordinates outside) the normal points
    from the corner to the point.
    """
    rows = np.arange(pb.shape[0])
    gap = np.abs(pb) - half
    k = np.argmax(gap, axis=1)
    nb = np.zeros_like(pb)
    nb[rows, k] = np.where(pb[rows, k] >= 0, 1.0, -1.0)
    sd = gap[rows, k]
    dnb = np.zeros((pb.shape[0], 2, 2))
    corner = (gap > 0).all(axis=1)
    if corner.any():
        d = pb[corner] - np.sign(pb[corner]) * half
        dist = np.hypot(d[:, 0], d[:, 1])
        nc = d / dist[:, None]
        nb[corner] = nc
        sd[corner] = dist
        dnb[corner] = (np.eye(2) - np.einsum("ni,nj->nij", nc, nc)) / dist[:, None, None]
    return sd, nb, dnb


def square_geometry(
    centre: np.ndarray,
    theta: float,
    points: np.ndarray,
    half: float,
    radius: float,
    cols: np.ndarray,
    translating: bool,
    derivatives: bool = True,
) -> PointGeometry:
    """Contact geometry of the points against the square, with local derivatives.

    Parameters
    ----------
    centre : (2,) box centre (ignored in the rows when ``translating`` is False).
    theta : box yaw [rad].
    points : (N, 2) pusher points, world frame.
    half, radius : half side of the square and pusher radius [m].
    cols : (N, k) int, indices of each point's local coordinates in the task's ``q``.
    translating : local coordinates ``[c_x, c_y, theta, p_x, p_y]`` (True, k = 5) or
        ``[theta, p_x, p_y]`` (False, k = 3).
    derivatives : with False (line-search rollouts) ``dphi, dJn, dJt`` are None.
    """
    N = points.shape[0]
    R = rotation(theta)
    d = points - centre
    pb = d @ R  # rows: R^T d_i
    sd, nb, dnb = square_closest(pb, half)
    phi = sd - radius
    n = nb @ R.T
    t = n @ J90.T
    a_n = -cross(d, n)
    a_t = -cross(d, t) + phi + radius
    th, px = (2, 3) if translating else (0, 1)  # local index of theta and of p_x
    k = 5 if translating else 3
    Jn = np.zeros((N, k))
    Jt = np.zeros((N, k))
    Jn[:, th], Jt[:, th] = a_n, a_t
    Jn[:, px : px + 2], Jt[:, px : px + 2] = n, t
    if translating:
        Jn[:, 0:2], Jt[:, 0:2] = -n, -t
    if not derivatives:
        return PointGeometry(phi=phi, cols=cols, Jn=Jn, Jt=Jt, dphi=None, dJn=None, dJt=None)
    # normals: dn/dtheta = J n + R dnb (-J p_b), dn/dp = R dnb R^T (and dn/dc = -dn/dp)
    dn_dp = np.einsum("ab,ibc,dc->iad", R, dnb, R)  # (N, 2, 2)
    dn_dth = n @ J90.T + np.einsum("ab,ibc,ic->ia", R, dnb, -(pb @ J90.T))
    dt_dp = np.einsum("ab,ibc->iac", J90, dn_dp)
    dt_dth = dn_dth @ J90.T
    Jd = d @ J90.T  # J d_i
    # d x n = (J d) . n:  d/dd = -t + dn_dp' J d,  d/dtheta = (J d) . dn_dtheta
    dxn_dp = -t + np.einsum("iab,ia->ib", dn_dp, Jd)
    dxt_dp = n + np.einsum("iab,ia->ib", dt_dp, Jd)
    dxn_dth = np.einsum("ia,ia->i", Jd, dn_dth)
    dxt_dth = np.einsum("ia,ia->i", Jd, dt_dth)
    P = slice(px, px + 2)

    dphi = np.zeros((N, k))
    dphi[:, th] = a_n  # d phi / d theta = -(d x n)
    dphi[:, P] = n
    dJn = np.zeros((N, k, k))
    dJt = np.zeros((N, k, k))
    dJn[:, th, th] = -dxn_dth
    dJt[:, th, th] = -dxt_dth + a_n
    dJn[:, th, P] = -dxn_dp
    dJt[:, th, P] = -dxt_dp + n
    dJn[:, P, th] = dn_dth
    dJt[:, P, th] = dt_dth
    dJn[:, P, P] = dn_dp
    dJt[:, P, P] = dt_dp
    if translating:
        C = slice(0, 2)
        dphi[:, C] = -n
        # rows depend on d = p - c: d/dc = -d/dp for every entry
        dJn[:, :, C] = -dJn[:, :, P]
        dJt[:, :, C] = -dJt[:, :, P]
        # the object-velocity entries are -n, -t
        dJn[:, C, :] = -dJn[:, P, :]
        dJt[:, C, :] = -dJt[:, P, :]
    return PointGeometry(phi=phi, cols=cols, Jn=Jn, Jt=Jt, dphi=dphi, dJn=dJn, dJt=dJt)
