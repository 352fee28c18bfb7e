r"""Exact conversion of polyhedral cone programs to QP form, shared by the QP backends.

A cone program ``min 1/2 x'Px + q'x  s.t.  Ax + s = b, s in K`` whose cones are all
polyhedral -- zero cones, orthants and second-order cones of dimension 1 or 2 -- is the QP

.. math::

    \min_x \tfrac12 x^\top P x + q^\top x
    \quad\text{s.t.}\quad E A x = E b, \qquad T A x \le T b,

where ``E`` selects the zero-cone rows and each row of ``T`` is one linear inequality
``t's >= 0`` on the slack ``s = b - Ax``:

- an orthant row or an SOC(1) ``(t)``: ``s_i >= 0``;
- an SOC(2) block ``(t, y)`` with ``|y| <= t``: the two rows ``t + y >= 0`` and
  ``t - y >= 0``.

With QP multipliers ``y`` (equalities) and ``lambda >= 0`` (inequalities) satisfying the QP
KKT conditions ``Px + q + A'E'y + A'T'lambda = 0`` and ``lambda o (T s) = 0``, the cone dual
is ``z = E'y + T'lambda``: then ``Px + q + A'z = 0`` directly, and on an SOC(2) block
``z = (l+ + l-, l+ - l-)`` lies in SOC(2) exactly when ``l+, l- >= 0``, and
``s o z = ((t+y) l+ + (t-y) l-, (t+y) l+ - (t-y) l-) = 0`` exactly when both pairs are
complementary. So the map is exact both ways: a QP optimum gives the cone optimum.

The row matrices depend only on the cone tuple and are cached (:func:`polyhedral_form`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.sparse as sp

from bilevel.cone_algebra import min_eigenvalue
from bilevel.cone_program import Cone, ConeProgram
from bilevel.errors import InvalidInputError, InvalidProgramError

__all__ = [
    "CONIC_BACKENDS_HINT",
    "NonPolyhedralConeError",
    "PolyhedralForm",
    "QPData",
    "brief_error",
    "probe_settings",
    "dual_infeasibility_direction",
    "polyhedral_form",
    "to_qp",
]

#: Backends that accept second-order cones of any dimension (named in error messages).
CONIC_BACKENDS_HINT = (
    "clarabel, or cvxpy:<SOLVER> with a conic solver (e.g. cvxpy:CLARABEL, cvxpy:SCS)"
)


class NonPolyhedralConeError(InvalidProgramError):
    """A QP backend was given a second-order cone of dimension >= 3 (not polyhedral)."""


@dataclass(frozen=True)
class PolyhedralForm:
    """The row map from the slack ``s`` (length ``m``) to QP equalities and inequalities.

    ``M = [E; T]`` stacks the zero-cone row selection ``E`` (``n_eq`` rows) on the
    inequality rows ``T`` (``n_in`` rows, one or two nonzeros each, ``T s >= 0``), so one
    product ``M A`` gives both constraint matrices and ``z = M' (y, lambda)`` maps the QP
    multipliers back.

    Attributes
    ----------
    m, n_eq, n_in : int
    M : ndarray, (n_eq + n_in, m)
        Read-only.
    Mt : ndarray, (m, n_eq + n_in)
        ``M.T``, contiguous.
    M_sparse : scipy.sparse.csr_array
        ``M`` for sparse programs.
    """

    m: int
    n_eq: int
    n_in: int
    M: np.ndarray
    Mt: np.ndarray
    M_sparse: sp.csr_array

    @property
    def E(self) -> np.ndarray:
        return self.M[: self.n_eq]

    @property
    def T(self) -> np.ndarray:
        return self.M[self.n_eq :]

    def cone_dual(self, y: np.ndarray | None, lam: np.ndarray | None) -> np.ndarray:
        """``z = E'y + T'lambda`` from the QP multipliers (``None`` counts as zeros)."""
        v = np.zeros(self.n_eq + self.n_in)
        if y is not None and self.n_eq:
            v[: self.n_eq] = y
        if lam is not None and self.n_in:
            v[self.n_eq :] = lam
        return self.Mt @ v


@dataclass
class QPData:
    """``min 1/2 x'Px + q'x  s.t.  A_eq x = b_eq,  G x <= h`` (``None`` for no rows)."""

    P: np.ndarray | sp.csc_array
    q: np.ndarray
    A_eq: np.ndarray | sp.csc_array | None
    b_eq: np.ndarray | None
    G: np.ndarray | sp.csc_array | None
    h: np.ndarray | None


@lru_cache(maxsize=512)
def _build(cones: tuple[Cone, ...]) -> PolyhedralForm | tuple[int, int]:
    """The form of a cone tuple, or ``(block index, dim)`` of the first non-polyhedral block."""
    eq: list[int] = []
    t_rows: list[int] = []
    t_cols: list[int] = []
    t_vals: list[float] = []
    k = 0
    row = 0
    for index, cone in enumerate(cones):
        if cone.kind == "zero":
            eq.extend(range(row, row + cone.dim))
        elif cone.kind == "nonneg" or cone.dim == 1:
            for j in range(row, row + cone.dim):
                t_rows.append(k)
                t_cols.append(j)
                t_vals.append(1.0)
                k += 1
        elif cone.dim == 2:
            # (t, y): t + y >= 0 then t - y >= 0
            t_rows += [k, k, k + 1, k + 1]
            t_cols += [row, row + 1, row, row + 1]
            t_vals += [1.0, 1.0, 1.0, -1.0]
            k += 2
        else:
            return index, cone.dim
        row += cone.dim
    m, n_eq = row, len(eq)
    rows = list(range(n_eq)) + [n_eq + r for r in t_rows]
    cols = eq + t_cols
    vals = [1.0] * n_eq + t_vals
    M_sparse = sp.csr_array((vals, (rows, cols)), shape=(n_eq + k, m))
    M = M_sparse.toarray()
    Mt = np.ascontiguousarray(M.T)
    M.setflags(write=False)
    Mt.setflags(write=False)
    return PolyhedralForm(m=m, n_eq=n_eq, n_in=k, M=M, Mt=Mt, M_sparse=M_sparse)


def polyhedral_form(cones: tuple[Cone, ...], backend: str) -> PolyhedralForm:
    """The cached :class:`PolyhedralForm` of ``cones``.

    Raises
    ------
    NonPolyhedralConeError
        A second-order cone of dimension >= 3; the message names ``backend`` and the
        backends that can solve it.
    """
    form = _build(cones)
    if isinstance(form, tuple):
        index, dim = form
        raise NonPolyhedralConeError(
            f"cones[{index}]",
            f"SOC({dim}) is not polyhedral: backend {backend!r} is a QP solver and accepts only "
            "zero cones, nonnegative orthants and second-order cones of dimension 1 or 2 "
            f"(converted exactly to linear rows). Use a conic backend instead: "
            f"{CONIC_BACKENDS_HINT}.",
        )
    return form


def to_qp(program: ConeProgram, form: PolyhedralForm, *, sparse: bool = False) -> QPData:
    """The QP of ``program`` (dense arrays, or CSC matrices with ``sparse=True``)."""
    b = np.asarray(program.b, dtype=float)
    Mb = form.M @ b
    if sparse:
        P = sp.csc_array(program.P)
        MA = sp.csr_array(form.M_sparse @ sp.csr_array(program.A))
        A_eq = sp.csc_array(MA[: form.n_eq]) if form.n_eq else None
        G = sp.csc_array(MA[form.n_eq :]) if form.n_in else None
    else:
        P, A = program.dense()
        MA = form.M @ A
        A_eq = MA[: form.n_eq] if form.n_eq else None
        G = MA[form.n_eq :] if form.n_in else None
    return QPData(
        P=P, q=np.asarray(program.q, dtype=float),
        A_eq=A_eq, b_eq=Mb[: form.n_eq] if form.n_eq else None,
        G=G, h=Mb[form.n_eq :] if form.n_in else None,
    )


def dual_infeasibility_direction(
    program: ConeProgram, x: np.ndarray, *, tolerance: float = 1e-6
) -> bool:
    """Whether the (large) iterate ``x`` runs off along a ray certifying unboundedness.

    For ``d = x / ||x||``: ``P d = 0``, ``q'd < 0`` and ``-A d`` in ``K`` (zero on zero-cone
    rows), each to ``tolerance`` relative to the data, mean the objective decreases without
    bound along ``d`` inside the feasible set: the primal is unbounded (dual infeasible).
    For backends that run into their iteration limit on unbounded programs (ProxQP).
    """
    norm = float(np.linalg.norm(x))
    if not np.isfinite(norm) or norm < 1e3:
        return False
    d = x / norm
    P, A = program.dense()
    q = np.asarray(program.q, dtype=float)
    scale = lambda M: max(1.0, float(np.abs(M).max()) if M.size else 0.0)  # noqa: E731
    if not q @ d < -tolerance * scale(q):
        return False
    if P.size and np.abs(P @ d).max() > tolerance * scale(P):
        return False
    r = -(A @ d)
    layout = program.layout
    bound = tolerance * scale(A)
    if layout.zero.size and np.abs(r[layout.zero]).max() > bound:
        return False
    eig = min_eigenvalue(layout, r)
    return not (eig.size and eig.min() < -bound)


def brief_error(exc: BaseException) -> str:
    """``Type: first line of the message``, for errors of wrapped solvers (pybind ones list
    every overload of a function otherwise)."""
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0][:300] if lines else ''}"


def probe_settings(
    run: Callable[[dict[str, Any]], Any],
    settings: dict[str, Any],
    given: dict[str, Any],
    defaults: dict[str, Any],
    name: str,
) -> None:
    """Check a backend's settings on a tiny problem: ``run(settings)`` must not raise.

    If the full ``settings`` are rejected, each user-given key is tried alone on top of the
    backend's ``defaults`` to name the culprit in the error.
    """
    try:
        run(settings)
        return
    except Exception as exc:  # noqa: BLE001 - any rejection: find the setting below
        error = exc
    for key, value in given.items():
        try:
            run({**defaults, key: value})
        except Exception as exc:  # noqa: BLE001
            raise InvalidInputError(
                f"solver.settings.{key}", f"rejected by {name}: {brief_error(exc)}"
            ) from None
    raise InvalidInputError("solver.settings", f"rejected by {name}: {brief_error(error)}")
