r"""Refinement and implicit differentiation of cone-program solutions.

At a primal-dual point ``(x, s, z)`` of ``min 1/2 x'Px + q'x  s.t.  Ax + s = b, s in K``
the (perturbed) KKT conditions are

.. math::

    P x + q + A^\top z = 0, \qquad A x + s = b, \qquad
    s \circ z = \kappa e, \quad s \in \mathcal K,\ z \in \mathcal K^*,

with :math:`\circ` the Jordan product and ``e`` the cone identity; ``kappa = 0`` is the
optimum, ``kappa > 0`` a point of the central path (the log-barrier smoothing of the
program). Differentiating with respect to the data gives, with
:math:`S = \operatorname{Arw}(s)`, :math:`Z = \operatorname{Arw}(z)`,

.. math::

    \begin{bmatrix} P & A^\top & 0 \\ A & 0 & I \\ 0 & S & Z \end{bmatrix}
    \begin{bmatrix} dx \\ dz \\ ds \end{bmatrix} =
    \begin{bmatrix} -dP\,x - dq - dA^\top z \\ db - dA\,x \\ 0 \end{bmatrix},

where zero-cone rows read ``ds = 0`` instead of the third block row. Eliminating
``ds = (db - dA x) - A dx`` leaves the (n + m) system

.. math::

    K \begin{bmatrix} dx \\ dz \end{bmatrix} =
    \begin{bmatrix} -dP\,x - dq - dA^\top z \\ -\tilde Z (db - dA\,x) \end{bmatrix},
    \qquad K = \begin{bmatrix} P & A^\top \\ -\tilde Z A & \tilde S \end{bmatrix},

with :math:`\tilde Z = Z` and :math:`\tilde S = S` on cone rows and
:math:`\tilde Z = I`, :math:`\tilde S = 0` on zero-cone rows. ``K`` is factored once and
reused for every parameter direction (:meth:`KKTSystem.jacobian`) and for the adjoint
(:meth:`KKTSystem.adjoint`). At a degenerate point (a block with ``s = z = 0``, or a
non-strictly complementary pair) ``K`` is singular; the system is then solved in the
least-squares sense and the result says so.

:func:`refine` polishes a backend's approximate optimum by semismooth Newton steps on the
projection form of the KKT conditions (robust at degenerate points) to a relative KKT
residual of about 1e-13, and :func:`central_point` reaches ``s o z = kappa e`` exactly by
damped Newton steps with the matrix ``K`` above, started from the solution split onto the
central path.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg.lapack import dgetrf as _getrf
from scipy.linalg.lapack import dgetrs as _getrs

from bilevel.cone_algebra import (
    arrow,
    jordan_product,
    max_step,
    min_eigenvalue,
    project_with_jacobian,
    split_complementary,
)
from bilevel.cone_program import ConeLayout, ConeProgram
from bilevel.errors import InvalidInputError, SolverError
from bilevel.solution import Solution

__all__ = [
    "KKTSystem",
    "SparseDirections",
    "SolutionAdjoint",
    "SolutionDerivative",
    "central_point",
    "kkt_residual",
    "refine",
    "solution_adjoint",
    "solution_derivative",
]

#: Pivot ratio of the LU factor below which the KKT matrix is treated as singular.
SINGULAR_PIVOT_RATIO = 1e-12

_settings: dict[str, Any] = {
    "compiled": os.environ.get("BILEVEL_COMPILED", "1").strip() not in ("0", "false", "no"),
}


def compiled_enabled() -> bool:
    """Whether compiled kernels are used (else the plain numpy code)."""
    return bool(_settings["compiled"])


@contextmanager
def use_compiled(enabled: bool = True) -> Iterator[None]:
    """Context manager: compiled kernels on (default) or off (the plain numpy reference).

    The default comes from the environment: ``BILEVEL_COMPILED=0`` turns them off.
    """
    previous = _settings["compiled"]
    _settings["compiled"] = bool(enabled)
    try:
        yield
    finally:
        _settings["compiled"] = previous


def _dense(program: ConeProgram) -> tuple[np.ndarray, np.ndarray]:
    return program.dense()


def _lu_solve(lu: tuple[np.ndarray, np.ndarray], rhs: np.ndarray, trans: bool) -> np.ndarray:
    """LU solve; several right-hand sides go column by column.

    On these small systems a multi-RHS ``getrs`` goes through threaded level-3 BLAS and
    was measured here at ~8 ms for a 12x12 system with 9 columns, against ~2 us per
    single-column (level-2) solve.
    """
    t = 1 if trans else 0
    if rhs.ndim == 1:
        return _getrs(lu[0], lu[1], rhs, trans=t)[0]
    out = np.empty_like(rhs, dtype=float)
    for j in range(rhs.shape[1]):
        out[:, j] = _getrs(lu[0], lu[1], rhs[:, j], trans=t)[0]
    return out


def kkt_residual(
    program: ConeProgram,
    x: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    kappa: float = 0.0,
) -> float:
    r"""Relative KKT residual of ``(x, s, z)`` at complementarity ``kappa``.

    The maximum of

    - dual: :math:`\|Px + q + A^\top z\|_\infty` over
      :math:`\max(1, \|Px\|_\infty, \|q\|_\infty, \|A^\top z\|_\infty)`
    - primal: :math:`\|Ax + s - b\|_\infty / \max(1, \|Ax\|_\infty, \|b\|_\infty, \|s\|_\infty)`
    - complementarity: :math:`\|s \circ z - \kappa e\|_\infty / \max(1, \|s\|_\infty \|z\|_\infty)`
      (on zero-cone rows: ``|s|``)
    - cone membership: the most negative eigenvalue of ``s`` or ``z`` over cone blocks,
      divided by ``max(1, ||s||, ||z||)``.
    """
    P, A = _dense(program)
    layout = program.layout
    Px, Atz, Ax = P @ x, A.T @ z, A @ x
    # infinity norms, one reduction per block of vectors
    rd, px, qn, atz = np.abs(np.stack([Px + program.q + Atz, Px, program.q, Atz])).max(axis=1)
    comp_vec = jordan_product(layout, s, z) - kappa * layout.identity
    comp_vec[layout.zero] = s[layout.zero]
    rp, ax, bn, sn, zn, cv = np.abs(
        np.stack([Ax + s - program.b, Ax, program.b, s, z, comp_vec])
    ).max(axis=1, initial=0.0)  # initial: programs without constraint rows (m = 0)
    dual = rd / max(1.0, px, qn, atz)
    primal = rp / max(1.0, ax, bn, sn)
    comp = cv / max(1.0, sn * zn)
    eig = min(min_eigenvalue(layout, s, scalar=True), min_eigenvalue(layout, z, scalar=True))
    cone = max(0.0, -eig) / max(1.0, sn, zn)
    return float(max(dual, primal, comp, cone))


class KKTSystem:
    """The factored reduced KKT matrix ``K`` at a point ``(x, s, z)``.

    Parameters
    ----------
    program : ConeProgram
    x, s, z : ndarray
        The point (an optimum for exact derivatives, a central-path point for smoothed ones).

    Attributes
    ----------
    degenerate : bool
        ``K`` is (numerically) singular; solves are least-squares (minimum norm).
    """

    def __init__(self, program: ConeProgram, x: np.ndarray, s: np.ndarray, z: np.ndarray):
        self.program = program
        self.x, self.s, self.z = x, s, z
        P, A = _dense(program)
        self._A = A
        layout = program.layout
        n, m = program.n, program.m
        Zt = arrow(layout, z)
        Zt[layout.zero, layout.zero] = 1.0
        St = arrow(layout, s)
        self._Zt = Zt
        K = np.empty((n + m, n + m))
        K[:n, :n] = P
        K[:n, n:] = A.T
        K[n:, :n] = -Zt @ A
        K[n:, n:] = St
        self.K = K
        self._lu = None
        lu, piv, info = _getrf(K)
        pivots = np.abs(np.diag(lu))
        self.degenerate = bool(
            info != 0 or pivots.min() <= SINGULAR_PIVOT_RATIO * max(pivots.max(), 1e-300)
        )
        if not self.degenerate:
            self._lu = (lu, piv)

    @property
    def n(self) -> int:
        return self.program.n

    def _solve(self, rhs: np.ndarray, trans: bool = False) -> np.ndarray:
        if self._lu is not None:
            return _lu_solve(self._lu, rhs, trans)
        K = self.K.T if trans else self.K
        return np.linalg.lstsq(K, rhs, rcond=None)[0]

    def solve_reduced(
        self, rhs_x: np.ndarray, rhs_b: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Solve for ``(dx, dz, ds)`` given ``rhs_x = -dP x - dq - dA'z`` and ``rhs_b = db - dA x``.

        Both may be (n,)/(m,) vectors or (n, p)/(m, p) matrices of p directions.
        """
        rhs = np.concatenate([rhs_x, -self._Zt @ rhs_b], axis=0)
        sol = self._solve(rhs)
        n = self.n
        dx, dz = sol[:n], sol[n:]
        ds = rhs_b - self._A @ dx
        ds[self.program.layout.zero] = 0.0
        return dx, dz, ds

    def jacobian(
        self,
        dP: np.ndarray | SparseDirections | None = None,
        dq: np.ndarray | None = None,
        dA: np.ndarray | None = None,
        db: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(dx, dz, ds)``, each (., p), along p data directions (omitted ones are zero).

        The directions are dense arrays ``dP`` (n, n, p), ``dq`` (n, p), ``dA`` (m, n, p),
        ``db`` (m, p), or one :class:`SparseDirections` passed as the first argument.
        """
        n, m = self.program.n, self.program.m
        if isinstance(dP, SparseDirections):
            return self.solve_reduced(*dP.contract(self.x, self.z, n, m))
        p = _num_directions(dP, dq, dA, db)
        rhs_x = np.zeros((n, p))
        rhs_b = np.zeros((m, p))
        if dP is not None:
            rhs_x -= np.einsum("ijp,j->ip", _check(dP, (n, n, p), "dP"), self.x)
        if dq is not None:
            rhs_x -= _check(dq, (n, p), "dq")
        if dA is not None:
            dA = _check(dA, (m, n, p), "dA")
            rhs_x -= np.einsum("ijp,i->jp", dA, self.z)
            rhs_b -= np.einsum("ijp,j->ip", dA, self.x)
        if db is not None:
            rhs_b += _check(db, (m, p), "db")
        return self.solve_reduced(rhs_x, rhs_b)

    def adjoint(
        self,
        gx: np.ndarray | None = None,
        gz: np.ndarray | None = None,
        gs: np.ndarray | None = None,
    ) -> SolutionAdjoint:
        r"""Gradients of ``L = gx'dx + gz'dz + gs'ds`` with respect to ``P, q, A, b``.

        With ``(w_1, w_2) = K^{-T} (g_x - A^\top g_s,\ g_z)`` and
        ``u = g_s - \tilde Z^\top w_2``: ``dL/dq = -w_1``, ``dL/db = u``,
        ``dL/dA = -(z w_1^\top + u x^\top)``, ``dL/dP = -(w_1 x^\top + x w_1^\top)/2``
        (the symmetric gradient: equal to ``-w_1 x^\top`` on symmetric perturbations).
        """
        n, m = self.program.n, self.program.m
        gx = np.zeros(n) if gx is None else _check(np.asarray(gx, float), (n,), "gx")
        gz = np.zeros(m) if gz is None else _check(np.asarray(gz, float), (m,), "gz")
        gs = np.zeros(m) if gs is None else _check(np.asarray(gs, float), (m,), "gs")
        gs = gs.copy()
        gs[self.program.layout.zero] = 0.0  # ds = 0 on zero rows
        w = self._solve(np.concatenate([gx - self._A.T @ gs, gz]), trans=True)
        w1, w2 = w[:n], w[n:]
        u = gs - self._Zt.T @ w2
        dP = -0.5 * (np.outer(w1, self.x) + np.outer(self.x, w1))
        dA = -(np.outer(self.z, w1) + np.outer(u, self.x))
        return SolutionAdjoint(dP=dP, dq=-w1, dA=dA, db=u, degenerate=self.degenerate)


def _num_directions(*arrays: np.ndarray | None) -> int:
    counts = {np.shape(a)[-1] for a in arrays if a is not None}
    if not counts:
        raise InvalidInputError("dP, dq, dA, db", "give at least one data direction")
    if len(counts) > 1:
        raise InvalidInputError(
            "dP, dq, dA, db", f"last axes must agree on the number of directions, got {counts}"
        )
    return counts.pop()


def _check(arr: np.ndarray, shape: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(arr, dtype=float)
    if arr.shape != shape:
        raise InvalidInputError(name, f"has shape {arr.shape}, expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(name, "contains non-finite entries")
    return arr


class SparseDirections:
    r"""Data derivatives along ``p`` directions in coordinate (COO) form.

    Entry ``e`` of ``dA = (rows, cols, dirs, vals)`` says
    :math:`\partial A_{r_e c_e} / \partial \theta_{k_e} = v_e` (duplicates add up), and the
    same for ``dP``, which lists the full symmetric perturbation (both triangles). ``dq``
    (n, p) and ``db`` (m, p) are dense. Tasks emit their data derivatives this way: a step's
    ``dA`` with respect to the state touches a few entries per row, where the dense
    (m, n, p) tensor of :meth:`KKTSystem.jacobian` grows with the cube of the size.

    The contraction with a point ``(x, z)`` gives the right-hand sides of the KKT
    derivative, ``rhs_x = -dP x - dq - dA' z`` (n, p) and ``rhs_b = db - dA x`` (m, p).
    """

    __slots__ = ("p", "dP", "dq", "dA", "db")

    def __init__(
        self,
        p: int,
        dP: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
        dq: np.ndarray | None = None,
        dA: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
        db: np.ndarray | None = None,
    ):
        self.p = int(p)
        self.dP = dP
        self.dq = dq
        self.dA = dA
        self.db = db

    @classmethod
    def from_dense(
        cls,
        dP: np.ndarray | None = None,
        dq: np.ndarray | None = None,
        dA: np.ndarray | None = None,
        db: np.ndarray | None = None,
    ) -> SparseDirections:
        """The nonzeros of dense ``dP`` (n, n, p) and ``dA`` (m, n, p)."""
        p = _num_directions(dP, dq, dA, db)

        def coo(t: np.ndarray | None):
            if t is None:
                return None
            idx = np.nonzero(t)
            return idx[0], idx[1], idx[2], t[idx]

        return cls(p, coo(dP), dq, coo(dA), db)

    def contract(
        self, x: np.ndarray, z: np.ndarray, n: int, m: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(rhs_x, rhs_b)`` at the point ``(x, z)`` (see the class docstring)."""
        p = self.p
        rhs_x = np.zeros((n, p)) if self.dq is None else -np.asarray(self.dq, dtype=float)
        rhs_b = np.zeros((m, p)) if self.db is None else np.array(self.db, dtype=float)
        if self.dP is not None:
            r, c, k, v = self.dP
            np.add.at(rhs_x, (r, k), -v * x[c])
        if self.dA is not None:
            r, c, k, v = self.dA
            np.add.at(rhs_x, (c, k), -v * z[r])
            np.add.at(rhs_b, (r, k), -v * x[c])
        return rhs_x, rhs_b


@dataclass
class SolutionDerivative:
    """Directional derivatives of the solution: ``dx`` (n, p), ``dz`` (m, p), ``ds`` (m, p).

    ``x, s, z`` is the point that was differentiated (the central-path point when
    ``kappa > 0``); ``degenerate`` says the KKT matrix was singular there and a
    least-squares solve was used.
    """

    dx: np.ndarray
    dz: np.ndarray
    ds: np.ndarray
    kappa: float
    degenerate: bool
    x: np.ndarray
    s: np.ndarray
    z: np.ndarray


@dataclass
class SolutionAdjoint:
    """Gradients of a scalar of the solution with respect to the data ``P, q, A, b``."""

    dP: np.ndarray
    dq: np.ndarray
    dA: np.ndarray
    db: np.ndarray
    degenerate: bool


def _newton(
    program: ConeProgram,
    x: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    kappa: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Newton direction on the KKT residual at complementarity ``kappa``."""
    layout = program.layout
    P, A = _dense(program)
    r1 = P @ x + program.q + A.T @ z
    r2 = A @ x + s - program.b
    r3 = jordan_product(layout, s, z) - kappa * layout.identity
    r3[layout.zero] = s[layout.zero]
    system = KKTSystem(program, x, s, z)
    # A dx + ds = -r2,  Z ds + S dz = -r3  ->  -Z A dx + S dz = -r3 + Z r2
    rhs = np.concatenate([-r1, -r3 + system._Zt @ r2])
    sol = system._solve(rhs)
    dx, dz = sol[: program.n], sol[program.n :]
    ds = -r2 - A @ dx
    return dx, ds, dz


def _split(layout: ConeLayout, s: np.ndarray, z: np.ndarray, kappa: float):
    s2, z2 = split_complementary(layout, s - z, kappa)
    z2[layout.zero] = z[layout.zero]
    return s2, z2


def refine(
    program: ConeProgram,
    x: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    *,
    max_steps: int = 10,
    tolerance: float = 1e-13,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, int]:
    r"""Polish an approximate optimum by semismooth Newton steps (``kappa = 0``).

    With ``w = s - z`` the KKT conditions are equivalent to (Moreau decomposition)
    ``s = Pi_K(w)``, ``z = Pi_K(w) - w`` and

    .. math::

        F(x, w) = \begin{bmatrix} P x + q + A^\top (\Pi_K(w) - w) \\ A x + \Pi_K(w) - b
        \end{bmatrix} = 0,
        \qquad J = \begin{bmatrix} P & A^\top (D - I) \\ A & D \end{bmatrix},

    ``D`` an element of the Jacobian of the projection. Unlike Newton on the Jordan
    product, this converges fast also at degenerate points (``s = z = 0`` in a block, or a
    non-strictly complementary pair), which optimized contact trajectories visit often.
    Returned ``s, z`` lie in their cones and are exactly complementary; a step is kept only
    if it lowers :func:`kkt_residual` (halving up to 4 times).

    Returns
    -------
    x, s, z, residual, steps
    """
    layout = program.layout
    P, A = _dense(program)
    q, b = program.q, program.b
    n, m = program.n, program.m
    w = s - z
    w[layout.zero] = -z[layout.zero]

    def residual(x_: np.ndarray, w_: np.ndarray):
        # s = Pi(w), z = Pi(w) - w are exactly complementary and in their cones, so only
        # the dual and primal rows of the KKT residual can be nonzero
        proj, D = project_with_jacobian(layout, w_)
        Px, Atz, Ax = P @ x_, A.T @ (proj - w_), A @ x_
        rd, rp = Px + q + Atz, Ax + proj - b
        nd = np.abs(np.stack([rd, Px, q, Atz])).max(axis=1)
        npr = np.abs(np.stack([rp, Ax, b, proj])).max(axis=1, initial=0.0)  # m = 0 too
        res = max(nd[0] / max(1.0, nd[1], nd[2], nd[3]), npr[0] / max(1.0, npr[1], npr[2], npr[3]))
        return res, rd, rp, proj, D

    best, rd, rp, proj, D = residual(x, w)
    steps = 0
    J = np.empty((n + m, n + m))
    J[n:, :n] = A
    for _ in range(max_steps):
        if best <= tolerance:
            break
        J[:n, :n] = P
        J[:n, n:] = A.T @ (D - np.eye(m))
        J[n:, n:] = D
        F = -np.concatenate([rd, rp])
        lu, piv, info = _getrf(J)
        step = _getrs(lu, piv, F)[0] if info == 0 else np.linalg.lstsq(J, F, rcond=None)[0]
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
    # complementarity and cone membership are exact after the projection, so the dual and
    # primal rows are the whole KKT residual (kkt_residual would return the same up to
    # rounding in SOC blocks)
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
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    r"""The central-path point ``s o z = kappa e`` (``kappa > 0``) near a solution.

    Start: ``(s, z)`` split onto the central path along ``s - z`` (exact complementarity,
    interior), then damped Newton steps on the perturbed KKT system with a
    fraction-to-boundary rule (0.99) that keeps ``s, z`` interior, until
    :func:`kkt_residual` at ``kappa`` is below ``tolerance``.

    Raises
    ------
    SolverError
        Status ``"centering_failed"`` if the tolerance is not met in ``max_steps`` steps.
    """
    if not kappa > 0:
        raise InvalidInputError("kappa", f"must be > 0 for the central path, got {kappa}")
    layout = program.layout
    s, z = _split(layout, s, z, kappa)
    s[layout.zero] = 0.0
    res = kkt_residual(program, x, s, z, kappa)
    for step in range(max_steps):
        if res <= tolerance:
            return x, s, z, step
        dx, ds, dz = _newton(program, x, s, z, kappa)
        alpha = min(1.0, 0.99 * max_step(layout, s, ds), 0.99 * max_step(layout, z, dz))
        x, s, z = x + alpha * dx, s + alpha * ds, z + alpha * dz
        s[layout.zero] = 0.0
        res = kkt_residual(program, x, s, z, kappa)
    if res <= 1e3 * tolerance:
        return x, s, z, max_steps
    raise SolverError("centering_failed", f"central path at kappa={kappa} not reached: {res:.2e}")


def _point(solution: Solution) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not solution.solved:
        raise SolverError(
            solution.status.value, f"cannot differentiate an unsolved program ({solution.status})"
        )
    return solution.x, solution.s, solution.z


def kkt_system(program: ConeProgram, solution: Solution, kappa: float = 0.0) -> KKTSystem:
    """The factored KKT system at the solution (``kappa = 0``) or its central point."""
    if not (np.isfinite(kappa) and kappa >= 0):
        raise InvalidInputError("kappa", f"must be finite and >= 0, got {kappa}")
    x, s, z = _point(solution)
    if kappa > 0:
        x, s, z, _ = central_point(program, x, s, z, kappa)
    return KKTSystem(program, x, s, z)


def solution_derivative(
    program: ConeProgram,
    solution: Solution,
    dP: np.ndarray | None = None,
    dq: np.ndarray | None = None,
    dA: np.ndarray | None = None,
    db: np.ndarray | None = None,
    kappa: float = 0.0,
) -> SolutionDerivative:
    """Derivative of ``(x, z, s)`` along p data directions (implicit function theorem).

    Parameters
    ----------
    program, solution
        A program and its solved :class:`~bilevel.Solution`.
    dP : (n, n, p), dq : (n, p), dA : (m, n, p), db : (m, p), optional
        Data directions; omitted ones are zero.
    kappa : float
        0 for the exact derivative; > 0 differentiates at the central-path point
        ``s o z = kappa e`` (smoothed through contact/stiction).

    Returns
    -------
    SolutionDerivative
        ``dx`` (n, p), ``dz`` (m, p), ``ds`` (m, p), and whether the point was degenerate.
    """
    system = kkt_system(program, solution, kappa)
    dx, dz, ds = system.jacobian(dP, dq, dA, db)
    return SolutionDerivative(
        dx=dx, dz=dz, ds=ds, kappa=kappa, degenerate=system.degenerate,
        x=system.x, s=system.s, z=system.z,
    )


def solution_adjoint(
    program: ConeProgram,
    solution: Solution,
    gx: np.ndarray | None = None,
    gz: np.ndarray | None = None,
    gs: np.ndarray | None = None,
    kappa: float = 0.0,
) -> SolutionAdjoint:
    """Vector-Jacobian product: gradients of ``gx'x + gz'z + gs's`` w.r.t. ``P, q, A, b``."""
    return kkt_system(program, solution, kappa).adjoint(gx, gz, gs)
