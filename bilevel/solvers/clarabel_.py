"""Clarabel backend through its native Python API.

Clarabel wants the upper triangle of ``P`` and ``A`` as CSC matrices. The backend keeps the
solver object and the CSC index pattern of the last program; when the next program has the
same cones and the same structure (``ConeProgram.structure`` masks, or the nonzero pattern
for programs without them) it only gathers the new values and calls ``solver.update``.
"""

from __future__ import annotations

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

_DEFAULTS: dict[str, Any] = {
    "verbose": False,
    "presolve_enable": False,  # data updates need the presolver off
    "input_sparse_dropzeros": False,  # ... and structural zeros kept
}


def _settings(overrides: dict[str, Any]) -> clarabel.DefaultSettings:
    settings = clarabel.DefaultSettings()
    allowed = sorted(n for n in dir(settings) if not n.startswith("_") and n != "default")
    for key, value in {**_DEFAULTS, **overrides}.items():
        if key not in allowed:
            raise InvalidInputError(
                f"solver.settings.{key}",
                f"not a Clarabel setting; allowed: {', '.join(allowed)}",
            )
        try:
            setattr(settings, key, value)
        except Exception as exc:  # noqa: BLE001 - any conversion failure (OverflowError, ...)
            raise InvalidInputError(
                f"solver.settings.{key}", f"bad value {value!r}: {exc}"
            ) from None
    return settings


class _Pattern:
    """CSC index pattern of a dense matrix restricted to a boolean mask."""

    def __init__(self, mask: np.ndarray):
        self.mask_t = np.ascontiguousarray(mask.T)
        cols, rows = np.nonzero(self.mask_t)  # column-major order of the original
        self.indices = rows.astype(np.int64)
        self.indptr = np.concatenate([[0], np.cumsum(self.mask_t.sum(axis=1))]).astype(np.int64)
        self.shape = mask.shape
        self.key = (mask.shape, self.mask_t.tobytes())

    def values(self, dense: np.ndarray) -> np.ndarray:
        return dense.T[self.mask_t]

    def matrix(self, dense: np.ndarray) -> sp.csc_matrix:
        return sp.csc_matrix((self.values(dense), self.indices, self.indptr), shape=self.shape)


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
        self._settings = _settings(settings)
        self._solver: Any = None
        self._key_seen: Any = None
        self._patterns: tuple[_Pattern, _Pattern] | None = None
        self._structure: Any = None
        self._cones_seen: Any = None

    def _key(self, program: ConeProgram, P: np.ndarray, A: np.ndarray):
        if program.structure is not None:
            P_mask, A_mask = program.structure
        else:
            P_mask, A_mask = P != 0, A != 0
        P_mask = np.triu(P_mask)  # the pattern gathers the upper triangle only
        return (program.cones, P_mask.shape, P_mask.tobytes(), A_mask.shape,
                A_mask.tobytes()), P_mask, A_mask

    def tightened(self) -> ClarabelBackend:
        """A (cached) copy with tight stopping tolerances, for the refinement fallback."""
        if self._tight is None:
            self._tight = ClarabelBackend(**{**self._user_settings, **self.TIGHT})
        return self._tight

    def _build(self, program: ConeProgram, pp: _Pattern, pa: _Pattern, P: np.ndarray,
               A: np.ndarray) -> Any:
        return clarabel.DefaultSolver(pp.matrix(P), np.asarray(program.q, float), pa.matrix(A),
                                      np.asarray(program.b, float), _cones(program),
                                      self._settings)

    def solve_raw(self, program: ConeProgram) -> RawSolution:
        t0 = time.perf_counter()
        P, A = program.dense()
        same = (program.structure is not None and program.structure is self._structure
                and program.cones == self._cones_seen)
        if not same:
            key, P_mask, A_mask = self._key(program, P, A)
        updated = self._solver is not None and (same or key == self._key_seen)
        if updated:
            pp, pa = self._patterns
            self._solver.update(P=pp.values(P), q=program.q, A=pa.values(A), b=program.b)
        else:
            pp, pa = _Pattern(P_mask), _Pattern(A_mask)
            self._solver = self._build(program, pp, pa, P, A)
            self._key_seen, self._patterns = key, (pp, pa)
        self._structure, self._cones_seen = program.structure, program.cones
        t1 = time.perf_counter()
        sol = self._solver.solve()
        t2 = time.perf_counter()
        name = str(sol.status).split(".")[-1]
        if updated and name != "Solved":
            # a kept solver scales updated data with the equilibration of the program it
            # was built for; far from it, Clarabel can stall (seen: MaxIterations on steps
            # a fresh solver solves in 12 iterations). Solve once more from scratch.
            self._solver = self._build(program, pp, pa, P, A)
            sol = self._solver.solve()
            t2 = time.perf_counter()
            name = str(sol.status).split(".")[-1]
        status = _STATUS.get(name, Status.NUMERICAL_ERROR)
        return RawSolution(
            x=np.asarray(sol.x, float), z=np.asarray(sol.z, float), s=np.asarray(sol.s, float),
            status=status, iterations=int(sol.iterations), backend_status=name,
            timings={"setup": t1 - t0, "solve": t2 - t1},
        )
