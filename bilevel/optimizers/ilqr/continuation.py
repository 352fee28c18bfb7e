r"""Continuation: a schedule of stages, each with its forward model and its kappa.

A schedule is a sequence of :class:`~bilevel.optimizers.base.ContinuationStage`. Stage
``s`` optimizes its forward model ``stage.dynamics`` (``None``: the problem's dynamics)
with Jacobians ``model.jacobians(x, u, t, kappa=stage.kappa)`` of that same model,
warm-started from the previous stage's controls (and from its trajectory, when the model
is the same object, so that no rollout is repeated).

Stall retries: if the first iteration of a stage accepts no step (and did not stop on the
gradient test), the stage restarts from its warm start with ``kappa *= stall_kappa_factor``,
up to ``stall_retries`` times (only when ``kappa > 0``); the last attempt runs normally.
``StageReport.kappa`` is the kappa finally used and ``StageReport.retries`` the number of
restarts (the scheduled value is ``kappa / stall_kappa_factor**retries``).

Solve counting: every model is wrapped in :class:`CountedModel` (``step`` and
``jacobians`` calls), and lower-level solves are read from a model's ``solve_count`` over
the windows in which that model alone is called (:class:`SolveCounter`), which is right
whether or not the models share one counter.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bilevel.errors import InvalidInputError
from bilevel.optimizers.base import ContinuationStage, StageReport

__all__ = ["CountedModel", "SolveCounter", "StageOutcome", "coerce_schedule", "run_schedule"]


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(
        v, (bool, np.bool_)
    )


_STAGE_FIELDS = ("kappa", "dynamics", "max_iterations", "label")


def coerce_schedule(schedule: Any, nx: int, nu: int) -> list[ContinuationStage]:
    """Validate a schedule (stages or mappings of their fields); default one exact stage.

    Raises :class:`~bilevel.errors.InvalidInputError` naming ``schedule[i].<field>``: a
    negative or non-finite kappa, ``max_iterations < 1``, or a stage model without
    ``step``/``jacobians`` or with other ``nx``/``nu`` than the problem's.
    """
    if schedule is None:
        return [ContinuationStage(kappa=0.0)]
    if isinstance(schedule, (ContinuationStage, Mapping)) or not isinstance(schedule, Sequence):
        raise InvalidInputError(
            "schedule", "must be a sequence of ContinuationStage (or mappings) or None"
        )
    if len(schedule) == 0:
        raise InvalidInputError("schedule", "must contain at least one stage")
    out = []
    for i, st in enumerate(schedule):
        name = f"schedule[{i}]"
        if isinstance(st, Mapping):
            unknown = set(st) - set(_STAGE_FIELDS)
            if unknown:
                raise InvalidInputError(f"{name}.{sorted(unknown)[0]}",
                                        f"unknown stage field; known: {', '.join(_STAGE_FIELDS)}")
            if "kappa" not in st:
                raise InvalidInputError(f"{name}.kappa", "is required")
            st = ContinuationStage(**st)
        if not isinstance(st, ContinuationStage):
            raise InvalidInputError(name, f"must be a ContinuationStage, got {type(st).__name__}")
        v = st.kappa
        if not _is_real(v) or not math.isfinite(float(v)) or float(v) < 0:
            raise InvalidInputError(f"{name}.kappa", f"must be a finite number >= 0, got {v!r}")
        mi = st.max_iterations
        if mi is not None and (not _is_int(mi) or mi < 1):
            raise InvalidInputError(
                f"{name}.max_iterations", f"must be an integer >= 1, got {mi!r}"
            )
        model = st.dynamics
        if model is not None:
            for attr in ("step", "jacobians"):
                if not callable(getattr(model, attr, None)):
                    raise InvalidInputError(f"{name}.dynamics",
                                            f"{type(model).__name__} has no {attr}()")
            if getattr(model, "nx", None) != nx or getattr(model, "nu", None) != nu:
                raise InvalidInputError(
                    f"{name}.dynamics", f"has nx={getattr(model, 'nx', None)!r}, "
                    f"nu={getattr(model, 'nu', None)!r}; the problem has nx={nx}, nu={nu}")
        out.append(ContinuationStage(
            kappa=float(v), dynamics=model, max_iterations=None if mi is None else int(mi),
            label=None if st.label is None else str(st.label),
        ))
    return out


class CountedModel:
    """Proxy of one forward model that counts its ``step`` and ``jacobians`` calls."""

    def __init__(self, obj: Any):
        self.obj = obj
        self.nx, self.nu = int(obj.nx), int(obj.nu)
        self.steps = 0
        self.jacobian_calls = 0
        self._step = obj.step
        self._jacobians = obj.jacobians

    def step(self, x: np.ndarray, u: np.ndarray, t: int | None) -> np.ndarray:
        self.steps += 1
        return self._step(x, u, t)

    def jacobians(self, x: np.ndarray, u: np.ndarray, t: int | None,
                  kappa: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        self.jacobian_calls += 1
        return self._jacobians(x, u, t, kappa=kappa)


def _solve_count(obj: Any) -> int | None:
    v = getattr(obj, "solve_count", None)
    return int(v) if _is_int(v) else None


class SolveCounter:
    """Lower-level solves, summed over windows in which only one model is called."""

    def __init__(self) -> None:
        self.total = 0

    def window(self, counted: CountedModel) -> tuple[int | None, int]:
        return (_solve_count(counted.obj), counted.steps)

    def close(self, counted: CountedModel, start: tuple[int | None, int]) -> None:
        before, steps_before = start
        after = _solve_count(counted.obj)
        if before is not None and after is not None:
            self.total += after - before
        else:
            self.total += counted.steps - steps_before


@dataclass
class StageOutcome:
    """The end of one attempt at a stage: its final controls, states and cost."""

    us: np.ndarray
    xs: np.ndarray
    cost: float
    iterations: int
    stop_reason: str
    stalled: bool
    initial_cost: float


#: ``solve_stage(model, us, xs_start, kappa, max_iterations, stage_index, attempt,
#: can_retry) -> StageOutcome``; ``xs_start`` is the rollout of ``us`` through ``model``
#: when already known (else None), ``can_retry`` whether a stall may end the attempt early.
StageSolver = Callable[..., StageOutcome]


@dataclass
class ScheduleResult:
    us: np.ndarray
    outcome: StageOutcome
    reports: list[StageReport]
    stage_info: list[dict[str, Any]]
    first_initial_cost: float


def run_schedule(
    stages: Sequence[ContinuationStage],
    models: Sequence[CountedModel],
    us: np.ndarray,
    solve_stage: StageSolver,
    solves: SolveCounter,
    *,
    max_iterations: int,
    stall_retries: int,
    stall_kappa_factor: float,
) -> ScheduleResult:
    """Run the stages in order (``models[s]`` is stage ``s``'s counted forward model)."""
    reports: list[StageReport] = []
    stage_info: list[dict[str, Any]] = []
    first_initial_cost: float | None = None
    outcome: StageOutcome | None = None
    prev_model: CountedModel | None = None
    for si, (st, model) in enumerate(zip(stages, models)):
        max_it = st.max_iterations if st.max_iterations is not None else max_iterations
        kappa = st.kappa
        retries = 0
        iterations = 0
        # the previous stage's final trajectory is this stage's start if the model is the same
        xs_start = outcome.xs if outcome is not None and model is prev_model else None
        window = solves.window(model)
        try:
            while True:
                can_retry = retries < stall_retries and kappa > 0
                outcome = solve_stage(model, us, xs_start, kappa, max_it, si, retries,
                                      can_retry)
                iterations += outcome.iterations
                if first_initial_cost is None:
                    first_initial_cost = outcome.initial_cost
                if not outcome.stalled:
                    break
                retries += 1
                kappa *= stall_kappa_factor
                # nothing was accepted: the attempt's start, i.e. its warm-start trajectory
                us, xs_start = outcome.us, outcome.xs
        finally:
            solves.close(model, window)
        prev_model = model
        us = outcome.us
        reports.append(StageReport(kappa=kappa, iterations=iterations, cost=outcome.cost,
                                   stop_reason=outcome.stop_reason, retries=retries,
                                   label=st.label))
        stage_info.append(dict(scheduled_kappa=st.kappa, kappa=kappa, label=st.label,
                               own_dynamics=st.dynamics is not None,
                               initial_cost=outcome.initial_cost, cost=outcome.cost,
                               iterations=iterations, retries=retries,
                               stop_reason=outcome.stop_reason))
    assert outcome is not None and first_initial_cost is not None
    return ScheduleResult(us, outcome, reports, stage_info, first_initial_cost)
