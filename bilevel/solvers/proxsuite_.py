"""ProxQP backend through proxsuite's native dense API (``proxsuite.proxqp.dense.QP``).

Polyhedral programs only (zero cones, orthants, SOC(1), SOC(2); see
:mod:`bilevel.solvers.polyhedral`). The backend keeps ProxQP solver objects in slots chosen
by ``key`` (``solve_raw(program, key=...)``; ``key=None`` is one default slot). A slot whose
dimensions match the new program gets ``qp.update(...)`` and a solve warm-started from that
slot's previous result (``InitialGuess.WARM_START_WITH_PREVIOUS_RESULT``), so a caller that
solves the same time step again and again (the dynamics inside an outer optimizer) passes the
time step as ``key`` and each step restarts from its own last answer. A failed solve empties
its slot, so the next one starts cold.

Settings are fields of ``proxsuite.proxqp.Settings`` (``eps_abs``, ``max_iter``, ...; enum
fields also take their member name as a string), plus three backend options: ``warm_start``
(default ``True``), ``cache_size`` (slots kept, least recently used dropped; 1024) and
``dense_backend`` (``"PrimalLDLT"``, the default, ``"PrimalDualLDLT"`` or ``"Automatic"``).

Why ``PrimalLDLT``: ProxQP's ``Automatic`` choice for these programs is ``PrimalDualLDLT``,
whose solves on an updated or warm-started QP depend on where the process's allocator put
ProxQP's work buffers (in the AVX2 build), so the same sequence of programs gave different
bits run to run and a plan drifted apart after a few dozen solves. Replaying one plan's 312
backend calls with different allocations in between: ``PrimalDualLDLT`` gave five different
answers in five runs (warm-started) and two in five (updated, cold); ``PrimalLDLT`` (and a
fresh QP per solve) gave one. ``PrimalLDLT`` takes more of ProxQP's iterations on these small
programs (about 1.3x the time per call), which buys the same numbers for the same config.

ProxQP does not detect unbounded programs (it stops at ``max_iter``); the backend then checks
whether the diverging iterate is a ray of unboundedness and reports ``DUAL_INFEASIBLE`` if so.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Hashable
from typing import Any

import numpy as np
from proxsuite import proxqp

from bilevel.cone_program import ConeProgram
from bilevel.errors import InvalidInputError
from bilevel.solution import Status

from . import RawSolution
from .polyhedral import dual_infeasibility_direction, polyhedral_form, to_qp

_Out = proxqp.QPSolverOutput
_STATUS = {
    _Out.PROXQP_SOLVED: Status.SOLVED,
    _Out.PROXQP_MAX_ITER_REACHED: Status.MAX_ITERATIONS,
    _Out.PROXQP_PRIMAL_INFEASIBLE: Status.PRIMAL_INFEASIBLE,
    # with primal_infeasibility_solving=True: the closest feasible problem was solved
    _Out.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: Status.PRIMAL_INFEASIBLE,
    _Out.PROXQP_DUAL_INFEASIBLE: Status.DUAL_INFEASIBLE,
    _Out.PROXQP_NOT_RUN: Status.NUMERICAL_ERROR,
}

_DEFAULTS: dict[str, Any] = {
    "eps_abs": 1e-9,  # refinement needs ~1e-6; ProxQP gets 1e-9 in a few more iterations
    "eps_rel": 0.0,
    "verbose": False,
}


def _settings(overrides: dict[str, Any]) -> dict[str, Any]:
    """Validated ``{field: value}`` for ``proxqp.Settings`` (values converted, not applied)."""
    probe = proxqp.dense.QP(1, 0, 0).settings
    allowed = sorted(n for n in dir(probe) if not n.startswith("_"))
    out: dict[str, Any] = {}
    for key, value in {**_DEFAULTS, **overrides}.items():
        if key not in allowed:
            raise InvalidInputError(
                f"solver.settings.{key}",
                "not a ProxQP setting; allowed: warm_start, cache_size, dense_backend, "
                + ", ".join(allowed),
            )
        current = getattr(probe, key)
        members = getattr(type(current), "__members__", None)
        if members is not None and isinstance(value, str):
            if value not in members:
                raise InvalidInputError(
                    f"solver.settings.{key}", f"bad value {value!r}; allowed: {', '.join(members)}"
                )
            value = members[value]
        try:
            setattr(probe, key, value)
        except Exception as exc:  # noqa: BLE001 - any conversion failure (OverflowError, ...)
            first = (str(exc).strip().splitlines() or [""])[0]
            raise InvalidInputError(
                f"solver.settings.{key}",
                f"bad value {value!r} (the default is {current!r}): {first}",
            ) from None
        out[key] = value
    return out


class _Slot:
    __slots__ = ("qp", "dims", "ready")

    def __init__(self, qp: Any, dims: tuple[int, int, int]):
        self.qp = qp
        self.dims = dims
        self.ready = False  # solved once: holds data to update and a result to start from


class ProxsuiteBackend:
    """ProxQP (dense) with solver reuse and per-``key`` warm starts."""

    name = "proxsuite"

    def __init__(
        self,
        *,
        warm_start: bool = True,
        cache_size: int = 1024,
        dense_backend: str = "PrimalLDLT",
        **settings: Any,
    ):
        if not isinstance(warm_start, bool):
            raise InvalidInputError(
                "solver.settings.warm_start", f"must be a bool, got {warm_start!r}"
            )
        if isinstance(cache_size, bool) or not isinstance(cache_size, int) or cache_size < 1:
            raise InvalidInputError(
                "solver.settings.cache_size", f"must be an int >= 1, got {cache_size!r}"
            )
        backends = proxqp.dense.DenseBackend.__members__
        if not isinstance(dense_backend, str) or dense_backend not in backends:
            raise InvalidInputError(
                "solver.settings.dense_backend",
                f"bad value {dense_backend!r}; allowed: {', '.join(backends)}",
            )
        self.dense_backend = dense_backend
        self._dense_backend = backends[dense_backend]
        self._settings = _settings(settings)
        self._user_guess = "initial_guess" in settings
        self.warm_start = warm_start
        self.cache_size = cache_size
        self._slots: OrderedDict[Hashable, _Slot] = OrderedDict()
        self._lower: dict[int, np.ndarray] = {}

    def forget(self, key: Hashable | None = None) -> None:
        """Drop the warm start kept for ``key`` (all of them with ``key=None``)."""
        if key is None:
            self._slots.clear()
        else:
            self._slots.pop(key, None)

    def _new_qp(self, dims: tuple[int, int, int]) -> Any:
        qp = proxqp.dense.QP(*dims, dense_backend=self._dense_backend)
        for key, value in self._settings.items():
            setattr(qp.settings, key, value)
        return qp

    def _minus_inf(self, k: int) -> np.ndarray:
        lower = self._lower.get(k)
        if lower is None:
            lower = self._lower[k] = np.full(k, -np.inf)
        return lower

    def solve_raw(self, program: ConeProgram, key: Hashable | None = None) -> RawSolution:
        """Solve ``program``, reusing (and warm-starting) the solver kept under ``key``."""
        t0 = time.perf_counter()
        form = polyhedral_form(program.cones, self.name)
        qp_data = to_qp(program, form)
        n = program.n
        dims = (n, form.n_eq, form.n_in)
        H = np.ascontiguousarray(qp_data.P, dtype=float)
        args = (H, qp_data.q, qp_data.A_eq, qp_data.b_eq, qp_data.G,
                self._minus_inf(form.n_in) if form.n_in else None, qp_data.h)
        slot = self._slots.get(key)
        if slot is not None and slot.dims == dims and slot.ready:
            self._slots.move_to_end(key)
            qp = slot.qp
            qp.update(*args, update_preconditioner=bool(qp.settings.update_preconditioner))
        else:
            slot = _Slot(self._new_qp(dims), dims)
            slot.qp.init(*args)
            self._slots[key] = slot
            self._slots.move_to_end(key)
            while len(self._slots) > self.cache_size:
                self._slots.popitem(last=False)
        t1 = time.perf_counter()
        qp = slot.qp
        qp.solve()
        t2 = time.perf_counter()
        res = qp.results
        info = res.info
        status = _STATUS.get(info.status, Status.NUMERICAL_ERROR)
        backend_status = str(info.status).split(".")[-1]
        x = np.array(res.x, dtype=float)  # copies: results are overwritten by the next solve
        if status is Status.MAX_ITERATIONS and dual_infeasibility_direction(program, x):
            status = Status.DUAL_INFEASIBLE
            backend_status += " (iterate diverges along a ray of unboundedness)"
        if status in (Status.SOLVED, Status.MAX_ITERATIONS) and np.all(np.isfinite(x)):
            z = form.cone_dual(np.array(res.y, dtype=float), np.array(res.z, dtype=float))
            s = np.asarray(program.b, float) - program.A @ x
        else:
            x, z, s = np.zeros(n), np.zeros(program.m), np.zeros(program.m)
        if status is Status.SOLVED:
            if self.warm_start and not slot.ready and not self._user_guess:
                qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            slot.ready = True
        else:
            self._slots.pop(key, None)  # start the next solve of this key cold
        return RawSolution(
            x=x, z=z, s=s, status=status, iterations=int(info.iter), backend_status=backend_status,
            timings={"setup": t1 - t0, "solve": t2 - t1},
        )
