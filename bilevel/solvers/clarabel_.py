"""Clarabel backend through its native Python API.

Clarabel wants the upper triangle of ``P`` and ``A`` as CSC matrices. The backend keeps the
solver object and the CSC index pattern of the last program; when the next program has the
same cones and the same structure it only gathers the new values and calls
``solver.update``. With ``ConeProgram.structure`` masks the kept pattern is the union of the
nonzeros seen so far within the masks (grown, with a new solver, when a new nonzero
appears), so a mask that bounds the nonzeros loosely costs nothing in the factorization;
without masks it is the nonzero pattern, compared per call. Sparse programs are passed as
they are, with a fresh solver.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import clarabel
import numpy as np
import scipy.sparse as sp

from bilevel.cone_program import ConeProgram
from bilevel.errors import InvalidInputError
from bilevel.solution import Status

from . import RawSolution

_STATUS = {
    "Solved": Status.SOLVED,
    "AlmostSolved": Status.INACCURATE,
    "InsufficientProgress": Status.INACCURATE,
    "PrimalInfeasible": Status.PRIMAL_INFEASIBLE,
    "AlmostPrimalInfeasible": Status.PRIMAL_INFEASIBLE,
    "DualInfeasible": Status.DUAL_INFEASIBLE,
    "AlmostDualInfeasible": Status.DUAL_INFEASIBLE,
    "MaxIterations": Status.MAX_ITERATIONS,
    "MaxTime": Status.MAX_TIME,
    "NumericalError": Status.NUMERICAL_ERROR,
}

#: Statuses after which a solve is tried once more with equilibration off.
_RETRY_UNEQUILIBRATED = ("MaxIterations", "NumericalError", "InsufficientProgress")

_DEFAULTS: dict[str, Any] = {
    "verbose": False,
    "presolve_enable": False,  # data updates need the presolver off
    "input_sparse_dropzeros": False,  # ... and structural zeros kept
}


@functools.cache
def _setting_names() -> tuple[str, ...]:
    """Clarabel's setting names, listed once (``dir()`` costs more than a small solve)."""
    return tuple(sorted(n for n in dir(clarabel.DefaultSettings())
                        if not n.startswith("_") and n != "default"))


def _settings(overrides: dict[str, Any]) -> clarabel.DefaultSettings:
    settings = clarabel.DefaultSettings()
    allowed = _setting_names()
    for key, value in {**_DEFAULTS, **overrides}.items():
        if key not in allowed:
            raise InvalidInputError(
                f"solver.settings.{key}",
                f"not a Clarabel setting; allowed: {', '.join(allowed)}",
            )
        default = getattr(settings, key)
        if (type(default) is float and isinstance(value, (int, float))
                and not isinstance(value, bool) and not value >= 0):
            # every real-valued setting is a tolerance, scaling, step or time: never below 0
            raise InvalidInputError(f"solver.settings.{key}",
                                    f"bad value {value!r}: must be a number >= 0 (inf allowed; "
                                    f"the default is {default!r})")
        try:
            setattr(settings, key, value)
        except Exception as exc:  # noqa: BLE001 - any conversion failure (OverflowError, ...)
            expected = ("a non-negative integer" if type(default) is int
                        else f"a {type(default).__name__}")
            raise InvalidInputError(
                f"solver.settings.{key}",
                f"bad value {value!r}: must be {expected} (the default is {default!r}); {exc}",
            ) from None
    return settings


class _Pattern:
    """CSC index pattern of a dense matrix restricted to a boolean mask.

    ``candidates`` (optional) is the set of entries that may ever be nonzero (a program's
    ``structure`` mask); :meth:`fits` checks that a new matrix has no nonzero among the
    candidates outside the pattern.
    """

    def __init__(self, mask: np.ndarray, candidates: np.ndarray | None = None):
        self.mask = mask
        mask_t = np.ascontiguousarray(mask.T)
        cols, rows = np.nonzero(mask_t)  # column-major order of the original
        self.indices = rows.astype(np.int64)
        self.indptr = np.concatenate([[0], np.cumsum(mask_t.sum(axis=1))]).astype(np.int64)
        self.flat = rows * mask.shape[1] + cols  # positions in the row-major dense matrix
        self.shape = mask.shape
        self.candidates = candidates
        self.outside = (None if candidates is None
                        else np.flatnonzero(candidates & ~mask))

    def values(self, dense: np.ndarray) -> np.ndarray:
        return dense.ravel()[self.flat]

    def fits(self, dense: np.ndarray) -> bool:
        return not dense.ravel()[self.outside].any()

    def grown(self, dense: np.ndarray) -> _Pattern:
        return _Pattern(self.mask | ((dense != 0) & self.candidates), self.candidates)

    def matrix(self, dense: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((self.values(dense), self.indices, self.indptr), shape=self.shape)


def _as_csc(M: Any) -> Any:
    """``M`` as a float64 scipy CSC matrix or array: ``M`` itself when it is one (no copy;
    converting a small matrix costs about as much as Clarabel's solve)."""
    if sp.issparse(M) and M.format == "csc" and M.dtype == np.float64:
        return M
    return sp.csc_matrix(M, dtype=float)


def _upper_triangle(M: Any) -> Any:
    """``sp.triu(M, format="csc")`` without the COO round trip (the same arrays: canonical
    CSC, explicit zeros kept), which costs more than Clarabel on a small program. The index
    arrays keep ``M``'s dtype: mixed ones send scipy's constructor down its slow path."""
    if not M.has_canonical_format:
        M = M.copy()
        M.sum_duplicates()
    index = M.indices.dtype
    columns = np.repeat(np.arange(M.shape[1], dtype=index), np.diff(M.indptr))
    keep = M.indices <= columns
    indptr = np.zeros(M.shape[1] + 1, dtype=index)
    np.cumsum(np.bincount(columns[keep], minlength=M.shape[1]), out=indptr[1:])
    return sp.csc_matrix((M.data[keep], M.indices[keep], indptr), shape=M.shape)


def _same_structure(new: Any, old: Any) -> bool:
    """The same masks: the same object (programs built in a loop), or equal arrays."""
    if new is old:
        return True
    if old is None:
        return False
    return all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(new, old))


def _cones(program: ConeProgram) -> list[Any]:
    out = []
    for cone in program.cones:
        if cone.kind == "zero":
            out.append(clarabel.ZeroConeT(cone.dim))
        elif cone.kind == "nonneg" or cone.dim == 1:
            out.append(clarabel.NonnegativeConeT(cone.dim))
        else:
            out.append(clarabel.SecondOrderConeT(cone.dim))
    return out


class ClarabelBackend:
    """Clarabel with solver reuse. ``settings`` are ``clarabel.DefaultSettings`` fields."""

    name = "clarabel"

    #: stopping tolerances of :meth:`tightened`
    TIGHT = {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12,
             "tol_ktratio": 1e-9, "max_iter": 400}

    def __init__(self, **settings: Any):
        self._user_settings = dict(settings)
        self._tight: ClarabelBackend | None = None
        self._plain: ClarabelBackend | None = None
        self._settings = _settings(settings)
        self._solver: Any = None
        self._key_seen: Any = None
        self._patterns: tuple[_Pattern, _Pattern] | None = None
        self._structure: Any = None
        self._cones_seen: Any = None

    def _unequilibrated(self) -> ClarabelBackend:
        """A (cached) copy with Clarabel's equilibration off, the fallback of a stall."""
        if self._plain is None:
            self._plain = ClarabelBackend(**{**self._user_settings, "equilibrate_enable": False})
        return self._plain

    def solve_with_data(self, program: ConeProgram) -> Any:
        """Clarabel's own solution object for ``program`` (this copy's settings)."""
        self._prepare(program)
        return self._solver.solve()

    def tightened(self) -> ClarabelBackend:
        """A (cached) copy with tight stopping tolerances, for the refinement fallback."""
        if self._tight is None:
            self._tight = ClarabelBackend(**{**self._user_settings, **self.TIGHT})
        return self._tight

    def _build(self, program: ConeProgram, pp: _Pattern, pa: _Pattern,
               P: np.ndarray, A: np.ndarray) -> None:
        self._solver = clarabel.DefaultSolver(
            pp.matrix(P), np.asarray(program.q, float), pa.matrix(A),
            np.asarray(program.b, float), _cones(program), self._settings,
        )
        self._patterns = (pp, pa)

    def _prepare(self, program: ConeProgram) -> bool:
        """Update the kept solver, or build one (new structure, or new nonzeros); True when
        the kept solver was updated."""
        if program.is_sparse:  # sparse data: build from it directly, no dense detour
            P = _upper_triangle(_as_csc(program.P))
            A = _as_csc(program.A)
            self._solver = clarabel.DefaultSolver(
                P, np.asarray(program.q, float), A, np.asarray(program.b, float),
                _cones(program), self._settings)
            self._patterns = self._structure = self._key_seen = None
            return False
        P, A = program.dense()
        structure = program.structure
        if structure is not None:
            # the structure masks bound the nonzeros; the kept pattern is the union of the
            # nonzeros seen so far, so Clarabel factors what is there, not the whole mask
            if (self._solver is not None and program.cones == self._cones_seen
                    and _same_structure(structure, self._structure)):
                pp, pa = self._patterns
                self._structure = structure  # the next program is likely this object
                if pp.fits(P) and pa.fits(A):
                    self._solver.update(P=pp.values(P), q=program.q, A=pa.values(A),
                                        b=program.b)
                    return True
                self._build(program, pp.grown(P), pa.grown(A), P, A)
                return False
            P_cand = np.triu(np.asarray(structure[0], bool))
            A_cand = np.asarray(structure[1], bool)
            pp = _Pattern(np.triu(P != 0) & P_cand, P_cand)
            pa = _Pattern((A != 0) & A_cand, A_cand)
            self._build(program, pp, pa, P, A)
            self._structure, self._cones_seen = structure, program.cones
            self._key_seen = None
            return False
        P_mask, A_mask = np.triu(P != 0), A != 0
        key = (program.cones, P_mask.shape, P_mask.tobytes(), A_mask.shape, A_mask.tobytes())
        if self._solver is not None and key == self._key_seen:
            pp, pa = self._patterns
            self._solver.update(P=pp.values(P), q=program.q, A=pa.values(A), b=program.b)
            return True
        self._build(program, _Pattern(P_mask), _Pattern(A_mask), P, A)
        self._key_seen, self._structure, self._cones_seen = key, None, program.cones
        return False

    def solve_raw(self, program: ConeProgram) -> RawSolution:
        t0 = time.perf_counter()
        updated = self._prepare(program)
        t1 = time.perf_counter()
        sol = self._solver.solve()
        t2 = time.perf_counter()
        name = str(sol.status).split(".")[-1]
        if updated and name != "Solved":
            # a kept solver scales updated data with the equilibration of the program it
            # was built for; far from it, Clarabel can stall (seen: MaxIterations on steps
            # a fresh solver solves in 12 iterations). Solve once more from scratch.
            P, A = program.dense()
            self._build(program, *self._patterns, P, A)
            sol = self._solver.solve()
            t2 = time.perf_counter()
            name = str(sol.status).split(".")[-1]
        if name in _RETRY_UNEQUILIBRATED and self._settings.equilibrate_enable:
            # seen on box steps with a nearly singular P (the yaw inertia against the pusher
            # masses, 5 orders apart): the equilibrated problem stalls at MaxIterations with
            # a residual of 1, the unequilibrated one solves in 10 iterations
            sol = self._unequilibrated().solve_with_data(program)
            t2 = time.perf_counter()
            name = str(sol.status).split(".")[-1]
        return RawSolution(
            x=np.asarray(sol.x, float), z=np.asarray(sol.z, float), s=np.asarray(sol.s, float),
            status=_STATUS.get(name, Status.NUMERICAL_ERROR), iterations=int(sol.iterations),
            backend_status=name, timings={"setup": t1 - t0, "solve": t2 - t1},
        )
