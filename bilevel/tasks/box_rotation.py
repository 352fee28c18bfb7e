r"""The box-rotation task: a square box that only yaws, pushed by N points.

Geometry: box of side ``a`` centred at the origin, yaw ``theta``; pusher points ``p_i``
(world frame) of radius ``r_p``. For a point, with ``p_b = R(theta)^T p`` in the box frame,
the closest boundary point, outward normal ``n_b`` and signed distance ``sd`` of the square
are: face region (one coordinate outside the square) ``n_b`` = the face normal; corner
region ``n_b = (p_b - corner)/|p_b - corner|``; inside, the nearest face. Then
``phi = sd - r_p``, ``n = R n_b``, ``t = J n`` (``J`` = rotation by +90 degrees, i.e.
``zhat x``). The relative normal/tangential velocity of the point against the box point
``c = p - (phi + r_p) n`` is

.. math::

    J_n v = n^\top v_i - \omega\,(c \times n) = n^\top v_i - \omega\,(p \times n), \qquad
    J_t v = t^\top v_i - \omega\,(p \times t) + \omega\,(\phi + r_p).

Corner friction: each corner ``j`` carries the load ``N_j = m g / 4`` and slides at
``omega * zhat x c_j``; maximum dissipation of the four corner forces ``|f_j| <= mu_s N_j``
gives, because all corners share ``omega``, exactly the torque friction
``|tau_f| <= tau_max = sum_j mu_s N_j |c_j| = mu_s m g a / sqrt(2)`` (0.1387 N m for the
paper's box). The lower level therefore uses one epigraph variable ``sigma >= |omega|``
with cost ``h tau_max sigma`` instead of four SOC(3) blocks: the four-corner form has a
structurally zero row in each SOC(3) and non-unique corner duals whenever the box sticks,
which makes the KKT matrix singular exactly where iLQR starts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from contact_models.base import PointGeometry

J90 = np.array([[0.0, -1.0], [1.0, 0.0]])  # zhat x (.)


def rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z-component of a x b for (..., 2) arrays."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


@dataclass(frozen=True)
class BoxParameters:
    """Physical parameters of the task (config table ``[task]``)."""

    box_side: float = 0.02
    box_mass: float = 1.0
    mu_surface: float = 1.0
    mu_pusher: float = 0.5
    time_step: float = 0.05
    gravity: float = 9.81
    pusher_mass: float = 10.0
    pusher_radius: float = 0.001

    @property
    def inertia(self) -> float:
        """Yaw inertia of a uniform square plate, ``m a^2 / 6``."""
        return self.box_mass * self.box_side**2 / 6.0

    @property
    def corners(self) -> np.ndarray:
        """(4, 2) corner positions in the box frame."""
        h = self.box_side / 2
        return np.array([[h, h], [-h, h], [-h, -h], [h, -h]])

    @property
    def friction_torque_limit(self) -> float:
        """``sum_j mu_s (m g / 4) |c_j| = mu_s m g a / sqrt(2)``."""
        load = self.box_mass * self.gravity / 4.0
        return float(np.sum(self.mu_surface * load * np.linalg.norm(self.corners, axis=1)))

    @property
    def corner_radius(self) -> float:
        return self.box_side / np.sqrt(2.0)


def _square_closest(pb: np.ndarray, half: float):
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


def point_geometry(
    theta: float, points: np.ndarray, params: BoxParameters, derivatives: bool = True
) -> PointGeometry:
    """Contact geometry of the pusher points against the box, with q-derivatives.

    Velocity and configuration layout: ``[theta, p_1 (2), ..., p_N (2)]``. With
    ``derivatives=False`` (line-search rollouts) ``dphi, dJn, dJt`` are None.
    """
    N = points.shape[0]
    nq = 1 + 2 * N
    R = rotation(theta)
    pb = points @ R  # rows: R^T p_i
    sd, nb, dnb = _square_closest(pb, params.box_side / 2)
    phi = sd - params.pusher_radius
    n = nb @ R.T
    t = n @ J90.T
    # omega coefficients a_n = -(p x n), a_t = -(p x t) + phi + r_p, and their derivatives:
    # d(p x n)/dp = -t + dn_dp^T J p ; d(p x n)/dtheta = (J p) . dn_dth (same for t, with n)
    a_n = -cross(points, n)
    a_t = -cross(points, t) + phi + params.pusher_radius
    i = np.arange(N)
    cols = np.stack([1 + 2 * i, 2 + 2 * i], axis=1)  # (N, 2) coordinates of point i
    ic = i[:, None]
    Jn = np.zeros((N, nq))
    Jt = np.zeros((N, nq))
    Jn[i, 0], Jt[i, 0] = a_n, a_t
    Jn[ic, cols], Jt[ic, cols] = n, t
    if not derivatives:
        return PointGeometry(phi=phi, Jn=Jn, Jt=Jt, dphi=None, dJn=None, dJt=None)
    # normals: dn/dtheta = J n + R dnb (-J p_b), dn/dp = R dnb R^T
    dn_dp = np.einsum("ab,ibc,dc->iad", R, dnb, R)  # (N, 2, 2)
    dn_dth = n @ J90.T + np.einsum("ab,ibc,ic->ia", R, dnb, -(pb @ J90.T))
    dt_dp = np.einsum("ab,ibc->iac", J90, dn_dp)
    dt_dth = dn_dth @ J90.T
    Jp = points @ J90.T  # J p_i
    dpxn_dp = -t + np.einsum("iab,ia->ib", dn_dp, Jp)
    dpxt_dp = n + np.einsum("iab,ia->ib", dt_dp, Jp)
    dpxn_dth = np.einsum("ia,ia->i", Jp, dn_dth)
    dpxt_dth = np.einsum("ia,ia->i", Jp, dt_dth)
    dphi_dth = a_n  # d phi / d theta = -(p x n)

    dphi = np.zeros((N, nq))
    dphi[i, 0] = dphi_dth
    dphi[ic, cols] = n
    dJn = np.zeros((N, nq, nq))
    dJt = np.zeros((N, nq, nq))
    dJn[i, 0, 0] = -dpxn_dth
    dJt[i, 0, 0] = -dpxt_dth + dphi_dth
    dJn[ic, 0, cols] = -dpxn_dp
    dJt[ic, 0, cols] = -dpxt_dp + n
    dJn[ic, cols, 0] = dn_dth
    dJt[ic, cols, 0] = dt_dth
    block = (i[:, None, None], cols[:, :, None], cols[:, None, :])
    dJn[block] = dn_dp
    dJt[block] = dt_dp
    return PointGeometry(phi=phi, Jn=Jn, Jt=Jt, dphi=dphi, dJn=dJn, dJt=dJt)


def initial_points(offsets: np.ndarray, params: BoxParameters) -> np.ndarray:
    """(N, 2) points touching the left face at its centre, spread along it by ``offsets``."""
    x = -params.box_side / 2 - params.pusher_radius
    return np.column_stack([np.full(offsets.shape, x), offsets])
