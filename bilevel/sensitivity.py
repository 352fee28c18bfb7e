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

Three implementations sit behind these functions, chosen per program by
:func:`linear_algebra_path`: compiled kernels (:mod:`bilevel.kernels`, numba) for dense
programs up to :data:`DENSE_MAX` rows of ``K``, sparse LU factorizations (SuperLU,
:mod:`bilevel.sparse_kkt`) above that, and the plain numpy code here, the reference that the
others are tested against. ``BILEVEL_COMPILED=0`` in the environment, or
:func:`use_compiled` (``False``), selects the plain code instead of the compiled kernels.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp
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
    "DegenerateBlock",
    "KKTSystem",
    "SparseDirections",
    "SolutionAdjoint",
    "SolutionDerivative",
    "central_point",
    "compiled_enabled",
    "coulomb_fixed_point",
    "coulomb_shift_derivatives",
    "kkt_residual",
    "linear_algebra_path",
    "refine",
    "single_threaded_blas",
    "solution_adjoint",
    "solution_derivative",
    "use_compiled",
    "uses_sparse_path",
]

#: Pivot ratio of the LU factor below which the KKT matrix is treated as singular.
SINGULAR_PIVOT_RATIO = 1e-12

#: A primal row's scale is at least this many units of ``x`` seen through the row's largest
#: coefficient (see :func:`kkt_residual`).
RESIDUAL_FLOOR = 1e-8

#: A row's residual is measured against its own scale, but never against less than this
#: fraction of the largest row scale of the same kind: at the solve tolerance 1e-10 that is
#: 1e-16 of the largest terms, the rounding level of double precision (see
#: :func:`kkt_residual`).
RELATIVE_FLOOR = 1e-6

#: Programs whose reduced KKT matrix has more rows than this (n + m) take the sparse path.
DENSE_MAX = 300

#: A cone block is degenerate (not strictly complementary) when the smallest eigenvalue of
#: ``s + z`` is at most this fraction of ``max(||s||_inf, ||z||_inf)``.
DEGENERACY_TOLERANCE = 1e-9

_settings: dict[str, Any] = {
    "compiled": os.environ.get("BILEVEL_COMPILED", "1").strip() not in ("0", "false", "no"),
    "path": "auto",
}
_kernels_module: Any = None


def compiled_enabled() -> bool:
    """Whether dense programs go to the compiled kernels (else the plain numpy code)."""
    return bool(_settings["compiled"]) and _kernels() is not None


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


@contextmanager
def linear_algebra_path(path: str) -> Iterator[None]:
    """Context manager forcing ``"dense"`` or ``"sparse"`` linear algebra (``"auto"``: by size).

    ``"auto"`` takes the dense path (compiled or plain, see :func:`use_compiled`) when
    ``n + m <= DENSE_MAX``, else the sparse path.
    """
    if path not in ("auto", "dense", "sparse"):
        raise InvalidInputError("path", f"must be 'auto', 'dense' or 'sparse', got {path!r}")
    previous = _settings["path"]
    _settings["path"] = path
    try:
        yield
    finally:
        _settings["path"] = previous


_controller: Any = None


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Limit BLAS/LAPACK to one thread inside (threadpoolctl), whatever the environment
    sets. Used around the LAPACK and SuperLU calls of the plain and sparse paths and the
    least-squares fallbacks; the compiled kernels call no BLAS at all. (Entering costs
    ~20 us, so it is kept off the per-step hot path.)"""
    global _controller
    if _controller is None:
        from threadpoolctl import ThreadpoolController

        _controller = ThreadpoolController()
    with _controller.limit(limits=1, user_api="blas"):
        yield


def _kernels() -> Any:
    """The compiled kernels module (imports numba on first use), or None without numba."""
    global _kernels_module
    if _kernels_module is None:
        try:
            from bilevel import kernels
        except ImportError:  # pragma: no cover - numba is a dependency
            _kernels_module = False
        else:
            _kernels_module = kernels
    return _kernels_module or None


def uses_sparse_path(program: ConeProgram) -> bool:
    """Whether this program's KKT algebra takes the sparse path (see
    :func:`linear_algebra_path`)."""
    return _path(program) == "sparse"


def _path(program: ConeProgram) -> str:
    """``"compiled"``, ``"plain"`` or ``"sparse"`` for this program."""
    path = _settings["path"]
    if path == "sparse" or (path == "auto" and program.n + program.m > DENSE_MAX):
        return "sparse"
    return "compiled" if compiled_enabled() else "plain"


#: Up to this many rows of ``K`` the compiled LU takes columns in their natural order.
NATURAL_ORDER_MAX = 24
#: A factorization with more nonzeros than this times the first one seen under the same
#: column order (plus n + m) makes the order be recomputed from the union of the patterns.
FILL_GROWTH = 2.0


@dataclass
class _Order:
    structure: Any
    order: np.ndarray
    pattern: np.ndarray | None = None  # union of the KKT patterns the order was made for
    baseline: int | None = None  # factor size first seen with this order


_orders: dict[Any, _Order] = {}


def _order_entry(program: ConeProgram, P: np.ndarray, A: np.ndarray) -> _Order:
    N = program.n + program.m
    if N <= NATURAL_ORDER_MAX:
        key: Any = N
    elif program.structure is not None:
        key = (id(program.structure), program.cones)
    else:
        key = (program.cones, np.packbits(P != 0).tobytes(), np.packbits(A != 0).tobytes())
    hit = _orders.get(key)
    if hit is not None and (N <= NATURAL_ORDER_MAX or program.structure is None
                            or hit.structure is program.structure):
        return hit
    if N <= NATURAL_ORDER_MAX:
        entry = _Order(program.structure, np.arange(N, dtype=np.int64))
    else:
        kn = _kernels()
        pattern = kn.kkt_pattern(P, A, program.layout.blocks)
        entry = _Order(program.structure, kn.minimum_degree_order(pattern), pattern)
    if len(_orders) >= 256:
        _orders.pop(next(iter(_orders)))
    _orders[key] = entry
    return entry


def _order(program: ConeProgram, P: np.ndarray, A: np.ndarray) -> np.ndarray:
    """Fill-reducing column order for the compiled LU of this program's KKT matrices.

    Minimum degree on the nonzeros of the first program seen with a structure (programs
    rebuilt with the same ``structure`` masks share it, others with the same nonzero
    pattern). When a later factorization fills in much more (:func:`_note_fill`: the
    pattern has grown, e.g. more springs engaged), the order is recomputed from the union of
    the patterns. The order decides speed only, never the result.
    """
    return _order_entry(program, P, A).order


def _note_fill(program: ConeProgram, P: np.ndarray, A: np.ndarray, fill: int) -> None:
    entry = _order_entry(program, P, A)
    if entry.pattern is None or fill <= 0:
        return
    if entry.baseline is None:
        entry.baseline = fill
    elif fill > FILL_GROWTH * entry.baseline + program.n + program.m:
        kn = _kernels()
        entry.pattern = entry.pattern | kn.kkt_pattern(P, A, program.layout.blocks)
        entry.order = kn.minimum_degree_order(entry.pattern)
        entry.baseline = None


def _dense(program: ConeProgram) -> tuple[np.ndarray, np.ndarray]:
    """``(P, A)`` as C-contiguous float arrays (converted copies are kept on the program)."""
    P, A = program.P, program.A
    if (type(P) is np.ndarray and type(A) is np.ndarray and P.dtype == np.float64
            and A.dtype == np.float64 and P.flags.c_contiguous and A.flags.c_contiguous
            and P.flags.writeable and A.flags.writeable):
        return P, A
    cached = program.__dict__.get("_dense_c")
    if cached is None or cached[0] is not P or cached[1] is not A:
        Pd, Ad = program.dense()
        cached = (P, A, _f(Pd), _f(Ad))
        program.__dict__["_dense_c"] = cached
    return cached[2], cached[3]


def _vectors(program: ConeProgram) -> tuple[np.ndarray, np.ndarray]:
    return _f(program.q), _f(program.b)


def _f(v: np.ndarray, dtype: Any = np.float64) -> np.ndarray:
    """``v`` as a C-contiguous writable array of ``dtype``, copied only where it is not one.

    numba compiles a kernel per argument type and types a read-only array as another type
    than a writable one (a broadcast or a flagged array reaching a kernel would compile it
    once more), so every array the kernels take goes through here (or :func:`_i`)."""
    a = np.ascontiguousarray(v, dtype=dtype)
    return a if a.flags.writeable else a.copy()


def _i(v: np.ndarray) -> np.ndarray:
    """:func:`_f` for int64 arrays."""
    return _f(v, np.int64)


# --------------------------------------------------------------------------- residual
def _scaled_max(r: np.ndarray, scale: np.ndarray, floor: float) -> float:
    if scale.size == 0:
        return 0.0
    smax = float(scale.max())
    if smax == 0.0:
        return 0.0
    return float((np.abs(r) / np.maximum(scale, floor * smax)).max())


def _magnitudes(P, A):
    """``(|P|, |A|, |A|', max_k |A_ik|)``: computed once per pair of sparse matrices (every
    residual of a solve needs them; the sparse path's ``P, A`` are the program's own CSC
    copies, :func:`bilevel.sparse_kkt.csc`), per call for dense ones."""
    sparse = sp.issparse(A) and sp.issparse(P)
    if sparse:
        cached = A.__dict__.get("_bilevel_magnitudes")
        if cached is not None and cached[0] is P:
            return cached[1]
    absP, absA = abs(P), abs(A)
    if A.shape[0] and A.shape[1]:
        arow = absA.max(axis=1)
        arow = arow.toarray().ravel() if sp.issparse(arow) else arow
    else:
        arow = np.zeros(A.shape[0])
    out = (absP, absA, absA.T, arow)
    if sparse:
        A.__dict__["_bilevel_magnitudes"] = (P, out)
    return out


def _rows(P, q, A, b, x, s, z):
    """Dual/primal rows and their scales (sparse or dense ``P, A``)."""
    absP, absA, absAT, arow = _magnitudes(P, A)
    Px = P @ x
    rd = Px + q + A.T @ z
    ax = np.abs(x)
    dd = absP @ ax + np.abs(q) + absAT @ np.abs(z)
    rp = A @ x + s - b
    pd = absA @ ax + np.abs(b) + np.abs(s)
    if pd.size:
        pd = np.maximum(pd, RESIDUAL_FLOOR * arow)
    return rd, dd, rp, pd, Px


def _plain_residual(P, q, A, b, layout: ConeLayout, x, s, z, kappa: float) -> float:
    rd, dd, rp, pd, Px = _rows(P, q, A, b, x, s, z)
    zero = layout.zero
    rp[zero] = np.abs(rp[zero]) + np.abs(s[zero])
    dual = _scaled_max(rd, dd, RELATIVE_FLOOR)
    primal = _scaled_max(rp, pd, RELATIVE_FLOOR)
    comp_vec = jordan_product(layout, s, z) - kappa * layout.identity
    comp_vec[zero] = 0.0
    nn = layout.nonneg
    gap = (abs(float(x @ Px)) + abs(float(q @ x)) + abs(float(b @ z)) + kappa
           + float(np.abs(s[nn]) @ np.abs(z[nn])))
    for idx in layout.soc.values():
        gap += float(np.linalg.norm(s[idx], axis=1) @ np.linalg.norm(z[idx], axis=1))
    cnum = float(np.abs(comp_vec).max()) if comp_vec.size else 0.0
    comp = cnum / gap if cnum > 0 else 0.0
    cone = 0.0
    if min(min_eigenvalue(layout, s, scalar=True), min_eigenvalue(layout, z, scalar=True)) < 0:
        ps = project_with_jacobian(layout, s)[0]
        pz = project_with_jacobian(layout, z)[0]
        ds, dz = ps - s, pz - z
        ds[zero] = 0.0
        dz[zero] = 0.0
        cone = max(_scaled_max(ds, pd, RELATIVE_FLOOR),
                   _scaled_max(A.T @ dz, dd, RELATIVE_FLOOR))
    return float(max(dual, primal, comp, cone))


def kkt_residual(
    program: ConeProgram,
    x: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    kappa: float = 0.0,
) -> float:
    r"""Scaled KKT residual of ``(x, s, z)`` at complementarity ``kappa``.

    Every part is measured against the magnitudes of the terms it is made of, row by row,
    so that the number means the same on a program and on any diagonally rescaled copy of
    it (rows of ``A, b`` scaled, variables scaled, the objective scaled: what a solver's
    equilibration does), up to the floor below. The maximum of

    - dual: :math:`\max_j |Px + q + A^\top z|_j / d_j`,
      :math:`d = |P||x| + |q| + |A|^\top |z|`
    - primal: :math:`\max_i |Ax + s - b|_i / p_i`, :math:`p = |A||x| + |b| + |s|`; on
      zero-cone rows :math:`|s_i|` is added to the numerator (their slack must vanish)
    - complementarity: :math:`\|s \circ z - \kappa e\|_\infty / g` over cone rows, with
      the duality-gap scale
      :math:`g = |x^\top P x| + |q^\top x| + |b^\top z| + \sum_k \|s_k\| \|z_k\| + \kappa`
      (:math:`k` over cone blocks, orthant rows one by one)
    - cone membership: what projecting onto the cones would change, in the same row
      scales: :math:`\Pi_{\mathcal K}(s) - s` against ``p`` and
      :math:`A^\top (\Pi_{\mathcal K}(z) - z)` against ``d`` (cone rows only).

    Here ``|.|`` is elementwise. Two floors keep rows whose terms all (nearly) vanish from
    being measured against their own rounding noise: ``p_i`` is at least
    ``RESIDUAL_FLOOR * max_k |A_ik|`` (``RESIDUAL_FLOOR`` = 1e-8: one unit of ``x`` seen
    through the row's largest coefficient, which matters only where the solution itself is
    below 1e-8 units, such as a body at rest), and each of ``d_j``, ``p_i`` is at least
    ``RELATIVE_FLOOR`` = 1e-6 times the largest of its kind. The second is what double
    precision allows: at the solve tolerance 1e-10 it asks a row whose terms are all below
    1e-6 of the program's largest for an error of 1e-16 of those, the rounding level (a
    tighter floor asks for accuracy no arithmetic on the largest terms delivers; seen on
    LP-like Maros-Meszaros programs, whose exact-arithmetic-level rows then read 1e-9).
    The residual is invariant under scaling the objective, under scaling rows of
    ``(A, b)`` (blockwise for SOC) and variables as long as no floor is active, and the
    first floor scales with its row. Dual and primal
    parts lie in [0, 1]. A point with residual 1e-10 (the solve tolerance) is the exact
    KKT point of a program whose data differ from the given ones by about 1e-10 relative
    to the terms they meet.
    """
    q, b = _vectors(program)
    path = _path(program)
    kappa = float(kappa)
    if path == "compiled":
        P, A = _dense(program)
        return float(_kernels().kkt_residual(P, q, A, b, program.layout.blocks, _f(x), _f(s),
                                             _f(z), kappa, RELATIVE_FLOOR))
    if path == "sparse":
        from bilevel import sparse_kkt

        P, A = sparse_kkt.csc(program)
    else:
        P, A = _dense(program)
    return _plain_residual(P, q, A, b, program.layout, x, s, z, kappa)


# --------------------------------------------------------------------------- degeneracy
class DegenerateBlock(NamedTuple):
    """A cone block where ``s + z`` is not in the cone's interior (``s = z = 0`` in an
    orthant row, or a not strictly complementary SOC pair): ``block`` is its index in
    ``program.cones``, ``rows`` the rows of ``A`` concerned."""

    block: int
    kind: str
    rows: tuple[int, ...]


def _not_strictly_complementary(layout: ConeLayout, s: np.ndarray, z: np.ndarray) -> bool:
    """Some cone block has ``s + z`` within DEGENERACY_TOLERANCE of the boundary."""
    if layout.m == 0 or layout.m == layout.zero.size:
        return False
    scale = max(float(np.abs(s).max()), float(np.abs(z).max()), 1e-300)
    if compiled_enabled():
        smallest = _kernels().min_eigenvalue(layout.blocks, _f(s + z))
    else:
        smallest = min_eigenvalue(layout, s + z, scalar=True)
    return smallest <= DEGENERACY_TOLERANCE * scale


def degenerate_blocks(
    program: ConeProgram, s: np.ndarray, z: np.ndarray
) -> tuple[DegenerateBlock, ...]:
    """The cone blocks of ``program`` at which ``(s, z)`` is not strictly complementary."""
    layout = program.layout
    if layout.m == 0:
        return ()
    scale = max(float(np.abs(s).max()), float(np.abs(z).max()), 1e-300)
    tol = DEGENERACY_TOLERANCE * scale
    w = s + z
    out = []
    for k, (kind, start, dim) in enumerate(layout.blocks.tolist()):
        if kind == 1:
            rows = tuple(int(i) for i in range(start, start + dim) if w[i] <= tol)
            if rows:
                out.append(DegenerateBlock(k, "nonneg", rows))
        elif kind == 2:
            wb = w[start : start + dim]
            if wb[0] - np.linalg.norm(wb[1:]) <= tol:
                out.append(DegenerateBlock(k, "soc", tuple(range(start, start + dim))))
    return tuple(out)


# --------------------------------------------------------------------------- KKT system
def _power_of_two(v: np.ndarray) -> np.ndarray:
    """Nearest power of two in the log sense, elementwise (1 for 0): the compiled rule."""
    mantissa, exponent = np.frexp(np.where(v > 0, v, 1.0))
    return np.where(v > 0, np.ldexp(1.0, np.where(mantissa >= np.sqrt(0.5), exponent,
                                                  exponent - 1)), 1.0)


def _equilibration(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row scales to largest magnitude about 1, then column scales of the row-scaled
    matrix, as powers of two (exact), the same as the compiled LU's."""
    absM = np.abs(M)
    r = 1.0 / _power_of_two(absM.max(axis=1)) if M.size else np.ones(M.shape[0])
    c = 1.0 / _power_of_two((absM * r[:, None]).max(axis=0)) if M.size else np.ones(M.shape[1])
    return r, c


def _lu_factor(M: np.ndarray):
    """LU of the equilibrated ``R M C`` (LAPACK): ``((lu, piv, r, c), info, singular)``,
    singular by the pivot test of :data:`SINGULAR_PIVOT_RATIO`."""
    r, c = _equilibration(M)
    lu, piv, info = _getrf(r[:, None] * M * c[None, :])
    pivots = np.abs(np.diag(lu))
    singular = bool(info != 0 or pivots.min() <= SINGULAR_PIVOT_RATIO * max(pivots.max(), 1e-300))
    return (lu, piv, r, c), info, singular


def _lu_solve(lu: tuple, rhs: np.ndarray, trans: bool) -> np.ndarray:
    """Solve with :func:`_lu_factor`'s factors; several right-hand sides go column by column.

    On these small systems a multi-RHS ``getrs`` goes through threaded level-3 BLAS and
    was measured here at ~8 ms for a 12x12 system with 9 columns, against ~2 us per
    single-column (level-2) solve.
    """
    lu_, piv, r, c = lu
    t = 1 if trans else 0
    inner, outer = (c, r) if trans else (r, c)  # M x = b <=> (R M C)(C^-1 x) = R b
    if rhs.ndim == 1:
        return outer * _getrs(lu_, piv, inner * rhs, trans=t)[0]
    out = np.empty_like(rhs, dtype=float)
    for j in range(rhs.shape[1]):
        out[:, j] = outer * _getrs(lu_, piv, inner * rhs[:, j], trans=t)[0]
    return out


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
        A cone block is not strictly complementary (``s + z`` within
        ``DEGENERACY_TOLERANCE`` of the boundary, see :func:`degenerate_blocks`), or ``K``
        is (numerically) singular: the LU factor of ``K`` equilibrated (rows, then columns,
        to largest magnitude 1) has a pivot below 1e-12 times the largest. Solves then
        return the minimum-norm least-squares solution of the unscaled system.
    degenerate_blocks : tuple of DegenerateBlock
        When ``degenerate``: the cone blocks that are not strictly complementary (see
        :func:`degenerate_blocks`); empty if ``K`` is singular for another reason (linearly
        dependent active constraints, e.g. redundant equality rows).
    path : str
        ``"compiled"``, ``"plain"`` or ``"sparse"``: the implementation that factored ``K``.

    Notes
    -----
    At a degenerate orthant row (``s_i = z_i = 0``) the row of ``K`` that carries its
    complementarity vanishes, so the derivative is not unique: both one-sided derivatives
    (the row held active, ``ds_i = 0``, or inactive, ``dz_i = 0``) solve the remaining
    equations, and so does every point of the line through them. The least-squares
    fallback returns the point of that solution set with the smallest ``||(dx, dz)||``: a
    point on that line (for ``min x^2/2, x >= 0`` at ``q = 0`` it is the mean of the two
    one-sided derivatives; in general not necessarily between them).
    """

    def __init__(self, program: ConeProgram, x: np.ndarray, s: np.ndarray, z: np.ndarray):
        self.program = program
        self.x, self.s, self.z = x, s, z
        self.path = path = _path(program)
        layout = program.layout
        n, m = program.n, program.m
        self._factors: Any = None
        if path == "compiled":
            P, A = _dense(program)
            self._A = A
            self._zc = _f(z)
            K, factors, singular, fill = _kernels().kkt_factor(
                P, A, layout.blocks, _f(s), self._zc, _order(program, P, A),
                DEGENERACY_TOLERANCE)
            _note_fill(program, P, A, fill)
            singular = bool(singular)
            self._K = K
            self._factors = (K, factors, singular)
            self.degenerate = singular
        elif path == "sparse":
            from bilevel import sparse_kkt

            self._sparse = sparse_kkt.KKTFactor(program, x, s, z)
            self._A = self._sparse.A
            self.degenerate = self._sparse.singular
        else:
            P, A = _dense(program)
            self._A = A
            Zt = arrow(layout, z)
            Zt[layout.zero, layout.zero] = 1.0
            St = arrow(layout, s)
            self._Zt = Zt
            K = np.empty((n + m, n + m))
            K[:n, :n] = P
            K[:n, n:] = A.T
            K[n:, :n] = -Zt @ A
            K[n:, n:] = St
            self._K = K
            self._lu = None
            lu, _, singular = _lu_factor(K)
            self.degenerate = singular or _not_strictly_complementary(layout, s, z)
            if not self.degenerate:
                self._lu = lu
        self.degenerate_blocks: tuple[DegenerateBlock, ...] = (
            degenerate_blocks(program, s, z) if self.degenerate else ())

    @property
    def n(self) -> int:
        return self.program.n

    @property
    def K(self) -> Any:
        """The reduced KKT matrix (dense array; a sparse array on the sparse path)."""
        return self._sparse.K if self.path == "sparse" else self._K

    def _solve(self, rhs: np.ndarray, trans: bool = False) -> np.ndarray:
        if self.path == "compiled":
            vector = rhs.ndim == 1
            r = _f(rhs.reshape(-1, 1) if vector else rhs)
            out = _kernels().kkt_solve(*self._factors, r, trans)
            return out[:, 0] if vector else out
        if self._lu is not None:
            return _lu_solve(self._lu, rhs, trans)
        K = self._K.T if trans else self._K
        with single_threaded_blas():
            return np.linalg.lstsq(K, rhs, rcond=None)[0]

    def solve_reduced(
        self, rhs_x: np.ndarray, rhs_b: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Solve for ``(dx, dz, ds)`` given ``rhs_x = -dP x - dq - dA'z`` and ``rhs_b = db - dA x``.

        Both may be (n,)/(m,) vectors or (n, p)/(m, p) matrices of p directions.
        """
        if self.path == "compiled":
            vector = rhs_x.ndim == 1
            rx = _f(rhs_x.reshape(-1, 1) if vector else rhs_x)
            rb = _f(rhs_b.reshape(-1, 1) if vector else rhs_b)
            dx, dz, ds = _kernels().solve_reduced(*self._factors, self._A,
                                                  self.program.layout.blocks, self._zc, rx, rb)
            if vector:
                return dx[:, 0], dz[:, 0], ds[:, 0]
            return dx, dz, ds
        if self.path == "sparse":
            return self._sparse.solve_reduced(rhs_x, rhs_b)
        rhs = np.concatenate([rhs_x, -(self._Zt @ rhs_b)], axis=0)
        sol = self._solve(rhs)
        n = self.n
        dx, dz = sol[:n], sol[n:]
        ds = rhs_b - self._A @ dx
        ds[self.program.layout.zero] = 0.0
        return dx, dz, ds

    def _zt_times(self, v: np.ndarray) -> np.ndarray:
        if self.path == "compiled":
            return _kernels().arrow_times(self.program.layout.blocks, self._zc,
                                          _f(v.reshape(-1, 1)), True)[:, 0]
        return self._Zt @ v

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
        ``Z~`` is symmetric (arrow matrices are), so ``Z~' w_2 = Z~ w_2``. On the sparse
        path ``dP`` and ``dA`` are returned as sparse matrices with the patterns of the
        program's ``P`` and ``A`` (a gradient outside them is rarely wanted and would be
        dense); elsewhere they are dense.
        """
        n, m = self.program.n, self.program.m
        gx = np.zeros(n) if gx is None else _check(np.asarray(gx, float), (n,), "gx")
        gz = np.zeros(m) if gz is None else _check(np.asarray(gz, float), (m,), "gz")
        gs = np.zeros(m) if gs is None else _check(np.asarray(gs, float), (m,), "gs")
        gs = gs.copy()
        gs[self.program.layout.zero] = 0.0  # ds = 0 on zero rows
        if self.path == "sparse":
            w1, u = self._sparse.adjoint_vectors(gx, gz, gs)
        else:
            w = self._solve(np.concatenate([gx - self._A.T @ gs, gz]), trans=True)
            w1, w2 = w[:n], w[n:]
            u = gs - self._zt_times(w2)
        if self.path == "sparse":
            dP, dA = self._sparse.outer_gradients(w1, u, self.x, self.z)
        else:
            dP = -0.5 * (np.outer(w1, self.x) + np.outer(self.x, w1))
            dA = -(np.outer(self.z, w1) + np.outer(u, self.x))
        return SolutionAdjoint(dP=dP, dq=-w1, dA=dA, db=u, degenerate=self.degenerate,
                               degenerate_blocks=self.degenerate_blocks)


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


_NO_INT = np.zeros(0, dtype=np.int64)
_NO_FLOAT = np.zeros(0)
_NO_MATRIX = np.zeros((0, 0))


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

    def kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """The directions as the compiled kernels take them: ``dP`` (rows, cols, direction,
        values), ``dq``, ``dA`` (the same four), ``db``; (0, 0) arrays for absent ones."""
        dP = self.dP or (_NO_INT, _NO_INT, _NO_INT, _NO_FLOAT)
        dA = self.dA or (_NO_INT, _NO_INT, _NO_INT, _NO_FLOAT)
        dq = _NO_MATRIX if self.dq is None else _f(self.dq)
        db = _NO_MATRIX if self.db is None else _f(self.db)
        return (_i(dP[0]), _i(dP[1]), _i(dP[2]), _f(dP[3]), dq, _i(dA[0]), _i(dA[1]),
                _i(dA[2]), _f(dA[3]), db)

    def contract(
        self, x: np.ndarray, z: np.ndarray, n: int, m: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(rhs_x, rhs_b)`` at the point ``(x, z)`` (see the class docstring)."""
        p = self.p
        if compiled_enabled():
            return _kernels().contract(p, n, m, _f(x), _f(z), *self.kernel_arrays())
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
    ``kappa > 0``); ``degenerate`` says the KKT matrix was singular there and the
    minimum-norm least-squares solution is returned (see :class:`KKTSystem`);
    ``degenerate_blocks`` names the cone blocks responsible.
    """

    dx: np.ndarray
    dz: np.ndarray
    ds: np.ndarray
    kappa: float
    degenerate: bool
    x: np.ndarray
    s: np.ndarray
    z: np.ndarray
    degenerate_blocks: tuple[DegenerateBlock, ...] = field(default_factory=tuple)


@dataclass
class SolutionAdjoint:
    """Gradients of a scalar of the solution with respect to the data ``P, q, A, b``."""

    dP: Any
    dq: np.ndarray
    dA: Any
    db: np.ndarray
    degenerate: bool
    degenerate_blocks: tuple[DegenerateBlock, ...] = field(default_factory=tuple)


# --------------------------------------------------------------------------- refinement
def _newton(
    program: ConeProgram,
    x: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    kappa: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Newton direction on the KKT residual at complementarity ``kappa`` (plain path)."""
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
    if it lowers the dual and primal parts of :func:`kkt_residual` (halving up to 4 times).

    Returns
    -------
    x, s, z, residual, steps
        ``residual`` is :func:`kkt_residual` of the returned point (complementarity and
        cone membership are exact after the projection, so it is the dual and primal part).
    """
    return _refine(program, x, s, z, max_steps, tolerance)[:5]


def _equilibration_of(program: ConeProgram, sweeps: int = 12):
    """Ruiz scalings ``(e, d, c)`` of a program: variables ``x = e x~``, rows ``d`` (uniform
    within SOC blocks) and the objective ``c``, so that ``[[c E P E, E A' D], [D A E, 0]]``
    has rows and columns of infinity norm about 1 and ``c E q`` is of order 1."""
    P = sp.csc_array(program.P) if sp.issparse(program.P) else np.asarray(program.P, float)
    A = sp.csc_array(program.A) if sp.issparse(program.A) else np.asarray(program.A, float)
    n, m = program.n, program.m
    e, d = np.ones(n), np.ones(m)
    socs = list(program.layout.soc.values())

    def colmax(M):  # max over rows, per column
        if sp.issparse(M):
            return abs(M).max(axis=0).toarray().ravel() if M.shape[0] else np.zeros(M.shape[1])
        return np.abs(M).max(axis=0) if M.shape[0] else np.zeros(M.shape[1])

    for _ in range(sweeps):
        Ps = (P * e[None, :] * e[:, None]) if not sp.issparse(P) else (
            sp.diags(e) @ P @ sp.diags(e))
        As = (A * d[:, None] * e[None, :]) if not sp.issparse(A) else (
            sp.diags(d) @ A @ sp.diags(e))
        cn = np.maximum(colmax(Ps), colmax(As))
        rn = colmax(As.T) if m else np.zeros(0)
        for idx in socs:
            rn[idx] = rn[idx].max(axis=1, keepdims=True)
        e = e / np.sqrt(np.where(cn > 0, cn, 1.0))
        d = d / np.sqrt(np.where(rn > 0, rn, 1.0))
    Ps = (P * e[None, :] * e[:, None]) if not sp.issparse(P) else sp.diags(e) @ P @ sp.diags(e)
    pmax = float(abs(Ps).max()) if Ps.shape[0] else 0.0
    qmax = float(np.abs(e * program.q).max())
    c = 1.0 / max(pmax, qmax, 1e-300) if max(pmax, qmax) > 0 else 1.0
    return e, d, c


def _equilibrated_refine(program, x, s, z):
    """:func:`refine` on the Ruiz-equilibrated program, mapped back.

    The projection that refinement snaps ``(s, z)`` with compares ``s`` and ``z`` row by row
    in absolute terms; on a badly scaled program (rows over many decades, a large
    objective) Clarabel's interior point can sit on the wrong side of that comparison in a
    row of small scale. Equilibrated, the comparison is made at the rows' own scales.
    """
    e, d, c = _equilibration_of(program)
    if sp.issparse(program.P) or sp.issparse(program.A):
        P = sp.diags(c * e) @ sp.csc_array(program.P) @ sp.diags(e)
        A = sp.diags(d) @ sp.csc_array(program.A) @ sp.diags(e)
    else:
        P = (c * e[:, None]) * program.P * e[None, :]
        A = d[:, None] * program.A * e[None, :]
    scaled = ConeProgram(P, c * e * program.q, A, d * program.b, program.cones,
                         validate=False)
    xs, ss, zs, _, steps, _ = _refine(scaled, x / e, d * s, c * z / d)
    x2, s2, z2 = e * xs, ss / d, zs * d / c
    return x2, s2, z2, kkt_residual(program, x2, s2, z2), steps, None


def _refine(program, x, s, z, max_steps=10, tolerance=1e-13):
    """:func:`refine`, plus the objective where the compiled path has it (else None)."""
    path = _path(program)
    q, b = _vectors(program)
    if path == "compiled":
        P, A = _dense(program)
        x, s, z, best, steps, objective, fill = _kernels().refine(
            P, q, A, b, program.layout.blocks, _f(x), _f(s), _f(z), int(max_steps),
            float(tolerance), RELATIVE_FLOOR, _order(program, P, A))
        _note_fill(program, P, A, fill)
        return x, s, z, float(best), int(steps), float(objective)
    if path == "sparse":
        from bilevel import sparse_kkt

        return (*sparse_kkt.refine(program, x, s, z, max_steps=max_steps, tolerance=tolerance),
                None)
    layout = program.layout
    P, A = _dense(program)
    n, m = program.n, program.m
    w = s - z
    w[layout.zero] = -z[layout.zero]
    J = np.empty((n + m, n + m))
    J[n:, :n] = A

    def newton_step(D: np.ndarray, rd: np.ndarray, rp: np.ndarray) -> np.ndarray:
        J[:n, :n] = P
        J[:n, n:] = A.T @ (D - np.eye(m))
        J[n:, n:] = D
        F = -np.concatenate([rd, rp])
        lu, info, _ = _lu_factor(J)
        if info == 0:
            return _lu_solve(lu, F, False)
        with single_threaded_blas():
            return np.linalg.lstsq(J, F, rcond=None)[0]

    x, w, proj, best, steps = semismooth_newton(P, q, A, b, layout, x, w, newton_step,
                                                project_with_jacobian, max_steps, tolerance)
    return x, proj, proj - w, best, steps, None


def semismooth_newton(P, q, A, b, layout, x, w, newton_step, project, max_steps, tolerance):
    r"""The damped semismooth Newton loop of :func:`refine` on ``F(x, w) = 0``, shared by
    the dense and the sparse path: ``newton_step(D, r_dual, r_primal) -> [dx; dw]`` solves
    ``J [dx; dw] = -F`` and ``project(layout, w) -> (Pi(w), D)`` gives the projection and
    its Jacobian. A step is kept only if it lowers the dual and primal parts of the KKT
    residual (halving up to 4 times). Returns ``(x, w, Pi(w), residual, steps)``."""
    n = x.shape[0]

    def residual(x_: np.ndarray, w_: np.ndarray):
        # s = Pi(w), z = Pi(w) - w are exactly complementary and in their cones, so only
        # the dual and primal rows of the KKT residual can be nonzero
        proj, D = project(layout, w_)
        rd, dd, rp, pd, _ = _rows(P, q, A, b, x_, proj, proj - w_)
        res = max(_scaled_max(rd, dd, RELATIVE_FLOOR), _scaled_max(rp, pd, RELATIVE_FLOOR))
        return res, rd, rp, proj, D

    best, rd, rp, proj, D = residual(x, w)
    steps = 0
    for _ in range(max_steps):
        if best <= tolerance:
            break
        step = newton_step(D, rd, rp)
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
    return x, w, proj, best, steps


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
    x, s, z, steps, res = _central_point(program, x, s, z, kappa, max_steps, tolerance)
    if res <= tolerance or (steps == max_steps and res <= 1e3 * tolerance):
        return x, s, z, steps
    raise SolverError("centering_failed", f"central path at kappa={kappa} not reached: {res:.2e}")


def _central_point(program, x, s, z, kappa, max_steps, tolerance):
    """:func:`central_point` on the program's path, without the check:
    ``(x, s, z, steps, residual)``."""
    path = _path(program)
    if path == "compiled":
        q, b = _vectors(program)
        P, A = _dense(program)
        x, s, z, steps, res, fill = _kernels().central_point(
            P, q, A, b, program.layout.blocks, _f(x), _f(s), _f(z), float(kappa),
            int(max_steps), float(tolerance), RELATIVE_FLOOR, _order(program, P, A))
        _note_fill(program, P, A, fill)
        return x, s, z, int(steps), float(res)
    if path == "sparse":
        from bilevel import sparse_kkt

        return sparse_kkt.central_point(program, x, s, z, kappa, max_steps=max_steps,
                                        tolerance=tolerance)
    return _plain_central_point(program, x, s, z, kappa, max_steps, tolerance)


def coulomb_fixed_point(
    base: ConeProgram,
    first_row: int,
    nq: int,
    Jt: np.ndarray,
    cols: np.ndarray,
    mu: float,
    start: tuple[np.ndarray, np.ndarray, np.ndarray],
    shift: np.ndarray,
    *,
    stick_speed: float,
    max_programs: int,
    tolerance: float,
    max_steps: int,
    kkt_tolerance: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray, int, float] | None:
    r"""Coulomb's fixed point of polyhedral contact rows in one compiled call.

    ``base``'s rows ``first_row + 2i, + 1`` (Anitescu's two rows of point ``i``) get ``b``
    shifted by ``c_i = mu |J_t,i v|`` (``J_t`` (N, k) over the coordinates ``cols`` (N, k)
    of ``v = x[:nq]``) until ``c`` moves by at most ``tolerance``: Newton steps on
    ``c(v(c)) - c`` with ``dv/dc`` from the KKT derivative, the plain update after one that
    did not help, every program polished (:func:`refine`, at most ``max_steps`` steps) from
    the solution of the one before, the first from ``start = (x, s, z)`` with the shift
    ``shift`` (2N,). Returns ``(x, s, z, kkt residual, shift, programs, objective)``, or
    None where that does not finish: the program is not on the compiled path, a polish misses
    ``kkt_tolerance``, ``max_programs`` do not converge, or the Newton system on the shift is
    singular (the caller then takes a general loop).
    """
    if _path(base) != "compiled":
        return None
    P, A = _dense(base)
    q, b = _vectors(base)
    x, s, z = start
    x, s, z, residual, shift, programs, status, objective = _kernels().coulomb_fixed_point(
        P, q, A, b, base.layout.blocks, _order(base, P, A), int(first_row), int(nq), _f(Jt),
        _i(cols), float(mu), float(stick_speed), _f(x), _f(s), _f(z), _f(shift), int(max_programs),
        float(tolerance), int(max_steps), 1e-13, RELATIVE_FLOOR, float(kkt_tolerance),
        DEGENERACY_TOLERANCE)
    if status != 0:
        return None
    return x, s, z, float(residual), shift, int(programs), float(objective)


def coulomb_shift_derivatives(
    Jt: np.ndarray, dJt: np.ndarray, cols: np.ndarray, v: np.ndarray, mu: float, nq: int,
    stick_speed: float,
) -> tuple[np.ndarray, np.ndarray]:
    r"""The derivatives of the polyhedral Coulomb shift ``c_i = mu |J_t,i v|`` (both rows of
    point ``i``) over ``v`` and over ``q`` through ``J_t(q)`` (``dJt[i, a, b] = d J_t[i, a]
    / d q[cols[i, b]]``): two dense (2N, nq) arrays, compiled (0 at a sticking point,
    ``|J_t v| <= stick_speed``, where ``|.|`` has its kink)."""
    _, d_velocity, d_config = _kernels().anitescu_shift_derivatives(
        _f(Jt), _f(dJt), _i(cols), _f(v), float(mu), float(stick_speed),
        int(nq))
    return d_velocity, d_config


def central_derivative(
    program: ConeProgram, x: np.ndarray, s: np.ndarray, z: np.ndarray, kappa: float,
    directions: SparseDirections, nq: int, coulomb: CoulombRows | None = None, *,
    max_steps: int = 50, tolerance: float = 1e-13,
) -> np.ndarray | None:
    r"""``dx[:nq]/dtheta`` along ``directions`` at the central-path point of a solution, in
    one compiled call: :func:`central_point` (``kappa > 0``; ``kappa = 0`` the solution
    itself), the factored :class:`KKTSystem` there and :meth:`KKTSystem.jacobian`, or with
    ``coulomb`` the chain rule through Coulomb's fixed point on those rows,
    ``(I - S_c c_v) dv = S_theta + S_c [c_q, 0]`` (``S`` the program's derivative, ``c`` the
    shift): the same results and errors as those steps one after the other.

    None where the program is not on the compiled path or the chain's small system is
    exactly singular (callers take the general route).

    Raises
    ------
    SolverError
        ``"centering_failed"``, as :func:`central_point`.
    """
    if not kappa >= 0:
        raise InvalidInputError("kappa", f"must be >= 0, got {kappa}")
    if _path(program) != "compiled":
        return None
    P, A = _dense(program)
    q, b = _vectors(program)
    rows = _NO_COULOMB if coulomb is None else coulomb.kernel_arguments()
    dv, ok, steps, res, fill_central, fill_kkt = _kernels().central_derivative(
        P, q, A, b, program.layout.blocks, _order(program, P, A), _f(x), _f(s), _f(z),
        float(kappa), int(max_steps), float(tolerance), RELATIVE_FLOOR, DEGENERACY_TOLERANCE,
        int(directions.p), *directions.kernel_arrays(), int(nq), *rows)
    if kappa > 0:
        _note_fill(program, P, A, fill_central)
        if not (res <= tolerance or (steps == max_steps and res <= 1e3 * tolerance)):
            raise SolverError("centering_failed",
                              f"central path at kappa={kappa} not reached: {res:.2e}")
    _note_fill(program, P, A, fill_kkt)
    return dv if ok else None


@dataclass(frozen=True)
class CoulombRows:
    """Polyhedral contact rows under Coulomb's correction, for :func:`central_derivative`:
    two rows per point from ``first_row``, shifted by ``mu |J_t,i v|`` (``J_t`` (N, k) over
    the coordinates ``cols`` (N, k), its derivative ``dJt`` over them, at velocity ``v``)."""

    first_row: int
    Jt: np.ndarray
    dJt: np.ndarray
    cols: np.ndarray
    v: np.ndarray
    mu: float
    stick_speed: float

    def kernel_arguments(self) -> tuple[Any, ...]:
        return (int(self.first_row), _f(self.Jt), _f(self.dJt), _i(self.cols), _f(self.v),
                float(self.mu), float(self.stick_speed))


_NO_COULOMB = (0, np.zeros((0, 0)), np.zeros((0, 0, 0)), np.zeros((0, 0), dtype=np.int64),
               np.zeros(0), 0.0, 0.0)


def continued_refine(
    program: ConeProgram,
    x: np.ndarray,
    s: np.ndarray,
    z: np.ndarray,
    *,
    shrink: float = 0.1,
    stages: int = 40,
    accept: float = 1e-10,
    stage_steps: int = 25,
    max_steps: int = 120,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, int]:
    r""":func:`refine` after following the central path from an interior point to ``kappa -> 0``.

    The projection that :func:`refine` starts from decides each row's side of
    complementarity by comparing ``s`` and ``z`` in absolute terms; on badly scaled
    programs (rows of very different scales, LP-like degenerate vertices) an interior
    point with a duality measure far above zero can sit on the wrong side in a small
    row, and the Newton polish then stalls. This fallback first tracks the central path
    :math:`s \circ z = \kappa e` (:func:`central_point`) from
    :math:`\kappa_0 = \langle s, z\rangle / m_{\mathcal K}`, dividing ``kappa`` by
    ``1 / shrink`` while each stage reaches a residual of ``accept`` and halving the
    decrease (geometrically) when one does not (the first stage's point is kept either
    way), so that the final projection is taken where ``s o z`` is negligible row by row;
    then it polishes as :func:`refine` does.
    Each stage takes at most ``stage_steps`` Newton steps and all stages together at most
    ``max_steps`` (a fallback must not cost more than a few solves where it fails).

    Returns
    -------
    x, s, z, residual, steps
        ``residual`` is :func:`kkt_residual` of the returned point; ``steps`` counts the
        Newton steps of the polish and of every stage.
    """
    layout = program.layout
    x, s, z = (np.array(v, dtype=float) for v in (x, s, z))
    cone_rows = np.ones(program.m, dtype=bool)
    cone_rows[layout.zero] = False
    mu = float(np.abs(s[cone_rows]) @ np.abs(z[cone_rows])) / max(int(cone_rows.sum()), 1)
    steps = 0
    if mu > 0 and np.isfinite(mu):
        kappa, reached = mu, None
        for _ in range(stages):
            if steps >= max_steps:
                break
            xk, sk, zk, k_steps, res = _central_point(program, x, s, z, kappa,
                                                      min(stage_steps, max_steps - steps),
                                                      1e-13)
            steps += int(k_steps)
            if res <= accept or reached is None:
                # the first stage is kept even where it misses: its point is centred, and
                # polishing from there can succeed where polishing the raw point does not
                x, s, z, reached = xk, sk, zk, kappa
                kappa *= shrink
            else:
                kappa = math.sqrt(kappa * reached)  # a smaller decrease
                if kappa > 0.9 * reached:
                    break
            if kappa < 1e-20 * mu:
                break
    x, s, z, residual, polish_steps, _ = _refine(program, x, s, z)
    return x, s, z, float(residual), steps + int(polish_steps)


def _plain_central_point(program, x, s, z, kappa, max_steps, tolerance):
    layout = program.layout
    s, z = _split(layout, s, z, kappa)
    s[layout.zero] = 0.0
    res = kkt_residual(program, x, s, z, kappa)
    for step in range(max_steps):
        if res <= tolerance:
            return x, s, z, step, res
        dx, ds, dz = _newton(program, x, s, z, kappa)
        alpha = min(1.0, 0.99 * max_step(layout, s, ds), 0.99 * max_step(layout, z, dz))
        x, s, z = x + alpha * dx, s + alpha * ds, z + alpha * dz
        s[layout.zero] = 0.0
        res = kkt_residual(program, x, s, z, kappa)
    return x, s, z, max_steps, res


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
    dP: np.ndarray | SparseDirections | None = None,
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
        Data directions; omitted ones are zero. Or one :class:`SparseDirections` as ``dP``.
    kappa : float
        0 for the exact derivative; > 0 differentiates at the central-path point
        ``s o z = kappa e`` (smoothed through contact/stiction).

    Returns
    -------
    SolutionDerivative
        ``dx`` (n, p), ``dz`` (m, p), ``ds`` (m, p), whether the point was degenerate and
        which cone blocks made it so.
    """
    system = kkt_system(program, solution, kappa)
    dx, dz, ds = system.jacobian(dP, dq, dA, db)
    return SolutionDerivative(
        dx=dx, dz=dz, ds=ds, kappa=kappa, degenerate=system.degenerate,
        x=system.x, s=system.s, z=system.z, degenerate_blocks=system.degenerate_blocks,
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
