r"""The lower-level cone program in Clarabel's standard form.

.. math::

    \min_x \tfrac12 x^\top P x + q^\top x
    \quad\text{s.t.}\quad A x + s = b,\quad s \in \mathcal K,

with :math:`\mathcal K` a product of zero cones :math:`\{0\}^d`, nonnegative orthants
:math:`\mathbb R^d_+` and second-order cones
:math:`\{(t, y) \in \mathbb R \times \mathbb R^{d-1} : \|y\|_2 \le t\}`, whose blocks follow
the rows of ``A`` in order. All three cones are self-dual (the dual of the zero cone is the
whole space), so the dual variable ``z`` lies in :math:`\mathcal K^*`.

This module holds the data and its validation, nothing else.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import scipy.sparse as sp

from bilevel.errors import InvalidProgramError

__all__ = [
    "Cone",
    "ConeLayout",
    "ConeProgram",
    "NonnegativeCone",
    "SecondOrderCone",
    "ZeroCone",
    "cone_layout",
]

CONE_KINDS = ("zero", "nonneg", "soc")


@dataclass(frozen=True)
class Cone:
    """One cone block: ``kind`` in ``("zero", "nonneg", "soc")`` and its dimension."""

    kind: str
    dim: int

    def __post_init__(self) -> None:
        if self.kind not in CONE_KINDS:
            raise InvalidProgramError(
                "cones", f"unknown cone kind {self.kind!r}; allowed: {', '.join(CONE_KINDS)}"
            )
        if isinstance(self.dim, bool) or not isinstance(self.dim, (int, np.integer)):
            raise InvalidProgramError("cones", f"cone dimension must be an int, got {self.dim!r}")
        if self.dim < 1:
            raise InvalidProgramError(
                "cones", f"{self.kind} cone dimension must be >= 1, got {self.dim}"
            )
        object.__setattr__(self, "dim", int(self.dim))


def ZeroCone(dim: int) -> Cone:  # noqa: N802 - reads like a type, as in Clarabel
    """Equality rows: ``s = 0``."""
    return Cone("zero", dim)


def NonnegativeCone(dim: int) -> Cone:  # noqa: N802
    """Inequality rows: ``s >= 0`` elementwise."""
    return Cone("nonneg", dim)


def SecondOrderCone(dim: int) -> Cone:  # noqa: N802
    """``s = (t, y)`` with ``||y|| <= t``; ``dim`` counts ``t``."""
    return Cone("soc", dim)


def _as_cone(item: object, index: int) -> Cone:
    if isinstance(item, Cone):
        return item
    if isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str):
        return Cone(item[0], item[1])  # type: ignore[arg-type]
    raise InvalidProgramError(
        f"cones[{index}]",
        f"expected a Cone or a tuple (kind, dim) with kind in {CONE_KINDS}, got {item!r}",
    )


@dataclass(frozen=True)
class ConeLayout:
    """Index bookkeeping for a cone tuple, shared by the solvers and the sensitivity code.

    Attributes
    ----------
    zero, nonneg : ndarray of int
        Row indices of zero-cone and orthant rows.
    soc : dict[int, ndarray]
        For each SOC dimension ``d >= 2``, an (n_blocks, d) array of row indices. SOC(1)
        is the half line and is listed with ``nonneg``.
    identity : ndarray
        The cone identity ``e`` (1 on orthant rows and SOC heads, 0 elsewhere).
    blocks : ndarray of int64, (n_blocks, 3)
        ``[kind, first row, dim]`` per cone in row order, kind 0 zero, 1 orthant (also
        SOC(1)), 2 SOC: the layout as the compiled kernels (:mod:`bilevel.kernels`) take it.
    """

    m: int
    zero: np.ndarray
    nonneg: np.ndarray
    soc: dict[int, np.ndarray]
    identity: np.ndarray
    arrow_rows: np.ndarray
    arrow_cols: np.ndarray
    arrow_src: np.ndarray
    blocks: np.ndarray


@lru_cache(maxsize=256)
def cone_layout(cones: tuple[Cone, ...]) -> ConeLayout:
    """Build (and cache) the :class:`ConeLayout` of a cone tuple."""
    zero: list[int] = []
    nonneg: list[int] = []
    soc: dict[int, list[list[int]]] = {}
    kernel_blocks: list[tuple[int, int, int]] = []
    row = 0
    for cone in cones:
        idx = list(range(row, row + cone.dim))
        if cone.kind == "zero":
            zero += idx
            kernel_blocks.append((0, row, cone.dim))
        elif cone.kind == "nonneg" or cone.dim == 1:
            nonneg += idx
            kernel_blocks.append((1, row, cone.dim))
        else:
            soc.setdefault(cone.dim, []).append(idx)
            kernel_blocks.append((2, row, cone.dim))
        row += cone.dim
    m = row
    identity = np.zeros(m)
    identity[nonneg] = 1.0
    # Arrow matrix Arw(v) = [[v0, v1'], [v1, v0 I]] per SOC block, diag(v) on the orthant:
    # entries (rows[k], cols[k]) take v[src[k]].
    rows: list[int] = list(nonneg)
    cols: list[int] = list(nonneg)
    src: list[int] = list(nonneg)
    for blocks in soc.values():
        for blk in blocks:
            head = blk[0]
            identity[head] = 1.0
            for j in blk:
                rows.append(j)
                cols.append(j)
                src.append(head)
            for j in blk[1:]:
                rows += [head, j]
                cols += [j, head]
                src += [j, j]
    as_int = lambda v: np.asarray(v, dtype=np.intp)  # noqa: E731
    return ConeLayout(
        m=m,
        zero=as_int(zero),
        nonneg=as_int(nonneg),
        soc={d: np.asarray(b, dtype=np.intp) for d, b in soc.items()},
        identity=identity,
        arrow_rows=as_int(rows),
        arrow_cols=as_int(cols),
        arrow_src=as_int(src),
        blocks=np.asarray(kernel_blocks, dtype=np.int64).reshape(-1, 3),
    )


def _matrix(value: object, name: str, shape: tuple[int, int]) -> np.ndarray | sp.csc_array:
    if sp.issparse(value):
        mat = sp.csc_array(value, dtype=float)
        mat.sum_duplicates()
        mat.sort_indices()
        data = mat.data
    else:
        try:
            mat = np.array(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InvalidProgramError(name, f"must be a numeric matrix ({exc})") from None
        if mat.ndim != 2:
            raise InvalidProgramError(name, f"must be 2-D, got {mat.ndim}-D")
        data = mat
    if mat.shape != shape:
        raise InvalidProgramError(name, f"has shape {mat.shape}, expected {shape}")
    if not np.all(np.isfinite(data)):
        raise InvalidProgramError(name, "contains non-finite entries (nan or inf)")
    return mat


def _vector(value: object, name: str) -> np.ndarray:
    try:
        vec = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidProgramError(name, f"must be a numeric vector ({exc})") from None
    if vec.ndim != 1:
        raise InvalidProgramError(name, f"must be 1-D, got shape {vec.shape}")
    if not np.all(np.isfinite(vec)):
        raise InvalidProgramError(name, "contains non-finite entries (nan or inf)")
    return vec


#: Largest ``n`` whose ``P`` is checked for positive semidefiniteness in full (a Cholesky
#: factorization, about 10 ms at n = 1000); larger ``P`` get the necessary diagonal check.
PSD_CHECK_MAX_N = 1000


def _check_psd(P: np.ndarray | sp.csc_array) -> None:
    r"""Raise unless ``P`` (symmetric) is positive semidefinite to rounding.

    ``P + \tau I`` must have a Cholesky factor, :math:`\tau = 10^{-10} \|P\|_F`: a bound
    well above the rounding of a PSD matrix, :math:`|\lambda_{min}| \lesssim n \epsilon
    \|P\|_2`. A non-convex objective would make backends report stationary points
    (Clarabel: "solved") that are no minimum, and the KKT derivative meaningless.
    """
    n = P.shape[0]
    diag = P.diagonal()
    if diag.size and diag.min() < 0:
        i = int(np.argmin(diag))
        raise InvalidProgramError(
            "P", f"must be positive semidefinite (the objective convex), but P[{i}, {i}] = "
            f"{diag[i]:.3g} < 0")
    if n > PSD_CHECK_MAX_N:
        return
    dense = P.toarray() if sp.issparse(P) else P
    frobenius = float(np.linalg.norm(dense))
    if frobenius == 0.0:
        return
    try:
        np.linalg.cholesky(dense + 1e-10 * frobenius * np.eye(n))
    except np.linalg.LinAlgError:
        smallest = float(np.linalg.eigvalsh(dense)[0])
        raise InvalidProgramError(
            "P", f"must be positive semidefinite (the objective convex), but its smallest "
            f"eigenvalue is {smallest:.3g}") from None


class ConeProgram:
    r"""A convex QP/SOCP ``min 1/2 x'Px + q'x  s.t.  Ax + s = b, s in K``.

    Parameters
    ----------
    P : (n, n) array_like or scipy sparse matrix
        Symmetric positive semidefinite. The full matrix is given (not a triangle).
        Validation checks both (semidefiniteness by a Cholesky factorization for
        ``n <= PSD_CHECK_MAX_N``, by the sign of the diagonal above).
    q : (n,) array_like
    A : (m, n) array_like or scipy sparse matrix
    b : (m,) array_like
    cones : sequence of :class:`Cone` or ``(kind, dim)`` tuples
        Blocks in row order; ``kind`` is ``"zero"``, ``"nonneg"`` or ``"soc"`` and the
        dimensions must sum to ``m``.
    structure : (P_mask, A_mask), optional
        Boolean masks of the structurally nonzero entries of ``P`` and ``A`` (a superset of
        the nonzeros). Programs rebuilt with new values but the same structure let a
        backend update its data in place instead of rebuilding (Clarabel's ``update``).
    validate : bool
        Check shapes, finiteness, symmetry and cone dimensions (default). Code that builds
        programs in a hot loop from data it already trusts passes ``False``.

    Raises
    ------
    InvalidProgramError
        A ``ValueError`` whose ``field`` names the offending argument.
    """

    def __init__(
        self,
        P: object,
        q: object,
        A: object,
        b: object,
        cones: Sequence[Cone | tuple[str, int]],
        *,
        structure: tuple[np.ndarray, np.ndarray] | None = None,
        validate: bool = True,
    ):
        self.structure = structure
        if not validate:
            self.P, self.q, self.A, self.b = P, q, A, b  # type: ignore[assignment]
            self.cones = tuple(cones)  # type: ignore[arg-type]
            self.n, self.m = len(self.q), len(self.b)
            return
        q = _vector(q, "q")
        b = _vector(b, "b")
        n, m = q.shape[0], b.shape[0]
        if n < 1:
            raise InvalidProgramError("q", "the program needs at least one variable")
        P = _matrix(P, "P", (n, n))
        A = _matrix(A, "A", (m, n))
        asym = abs(P - P.T)
        asym_max = asym.max() if asym.shape[0] else 0.0
        scale = max(1.0, abs(P).max() if P.shape[0] else 0.0)
        if asym_max > 1e-12 * scale:
            raise InvalidProgramError("P", f"must be symmetric (max |P - P'| = {asym_max:.3g})")
        _check_psd(P)
        if isinstance(cones, (str, bytes)) or not isinstance(cones, Sequence):
            raise InvalidProgramError("cones", "must be a sequence of cones")
        cone_tuple = tuple(_as_cone(c, i) for i, c in enumerate(cones))
        total = sum(c.dim for c in cone_tuple)
        if total != m:
            raise InvalidProgramError(
                "cones", f"cone dimensions sum to {total} but A and b have {m} rows"
            )
        if structure is not None:
            P_mask, A_mask = (np.asarray(mk, dtype=bool) for mk in structure)
            if P_mask.shape != (n, n) or A_mask.shape != (m, n):
                raise InvalidProgramError("structure", "masks must have the shapes of P and A")
            Pd = P.toarray() if sp.issparse(P) else P
            Ad = A.toarray() if sp.issparse(A) else A
            if np.any(Pd[~P_mask] != 0) or np.any(Ad[~A_mask] != 0):
                raise InvalidProgramError("structure", "masks must cover every nonzero of P and A")
            self.structure = (P_mask, A_mask)
        self.P, self.q, self.A, self.b = P, q, A, b
        self.cones = cone_tuple
        self.n, self.m = n, m

    @cached_property
    def layout(self) -> ConeLayout:
        return cone_layout(self.cones)

    @property
    def is_sparse(self) -> bool:
        return sp.issparse(self.P) or sp.issparse(self.A)

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """``(P, A)`` as dense arrays."""
        P = self.P.toarray() if sp.issparse(self.P) else self.P
        A = self.A.toarray() if sp.issparse(self.A) else self.A
        return P, A

    def objective(self, x: np.ndarray) -> float:
        """``1/2 x'Px + q'x``."""
        return float(0.5 * x @ (self.P @ x) + self.q @ x)

    def replace(self, **changes: object) -> ConeProgram:
        """A validated copy with some of ``P, q, A, b, cones`` replaced."""
        data = {"P": self.P, "q": self.q, "A": self.A, "b": self.b, "cones": self.cones,
                "structure": self.structure}
        data.update(changes)
        return ConeProgram(**data)  # type: ignore[arg-type]

    def __repr__(self) -> str:
        kinds = ", ".join(f"{c.kind}({c.dim})" for c in self.cones)
        return f"ConeProgram(n={self.n}, m={self.m}, cones=[{kinds}])"
