"""Compile a study's numba kernels in parallel before its runs (a new machine's first run).

The compiled kernels are cached on disk once compiled (``cache=True``), but a worker
process compiles each kernel it meets the first time: with an empty cache every worker
of a study compiles the whole hot path itself, one kernel after the other. Most of it
splits into two independent parts, the forward step (program kernels, the polish, the
Coulomb fixed point) and the derivatives (the fused Jacobian kernel, the tasks' data
derivatives, the compiled backward pass), so two workers that each compile one part
first leave the whole path in the cache in about half the time, and the runs after them
load it.

:func:`warm_up` is such a task (the ``TaskFn`` of :mod:`bilevel.executors`). It only
compiles: it touches no state that the runs read (the column-order cache of
:mod:`bilevel.sensitivity` is restored), and any failure is returned, not raised (a run
then compiles what it needs itself). With a warm cache each part costs the loading that
the worker's first run would otherwise do.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["PARTS", "warm_up"]

#: the two parts, one per worker
PARTS = ("step", "derivatives")


def warm_up(payload: dict[str, Any], seed: Any = None) -> str:
    """Compile one part (``payload["part"]`` in :data:`PARTS`) of the kernels that the
    study config ``payload["config"]`` (a mapping) runs; returns ``"ok"`` or the error."""
    from bilevel import sensitivity

    saved = dict(sensitivity._orders)
    try:
        {"step": _step, "derivatives": _derivatives}[payload["part"]](payload["config"])
        return "ok"
    except Exception as exc:  # best effort: the runs compile whatever this did not
        return f"{type(exc).__name__}: {exc}"
    finally:
        sensitivity._orders.clear()
        sensitivity._orders.update(saved)


def _setup(config: dict[str, Any]) -> tuple[Any, np.ndarray, np.ndarray]:
    from bilevel.config import resolve
    from bilevel.dynamics import make_dynamics

    cfg = resolve(config)
    dynamics = make_dynamics(cfg)
    u = dynamics.task.initial_controls(cfg.task.horizon, cfg.optimizer.initial_force)[0]
    return dynamics, dynamics.x0, np.asarray(u, dtype=float)


def _step(config: dict[str, Any]) -> None:
    dynamics, x0, u = _setup(config)
    for model in (dynamics, dynamics.relaxed()):  # Coulomb's fixed point, Anitescu's cone
        model.step(x0, u, 0)  # a backend solve and its polish
        model.step(x0, u * (1.0 + 1e-3), 0)  # warm-started: Newton steps from it
    dynamics.signed_distance(x0)


def _derivatives(config: dict[str, Any]) -> None:
    from bilevel.dynamics import SolvedStep
    from bilevel.optimizers.ilqr.lqr import CostDerivatives, backward_pass
    from bilevel.solution import Solution, Status

    dynamics, x0, u = _setup(config)
    q, v_prev = dynamics._split(x0)
    program, data = dynamics.task.program(q, v_prev, u)
    # an interior point with the solution's types: the kernels compile for types, not values
    point = Solution(x=np.zeros(program.n), s=np.ones(program.m), z=np.ones(program.m),
                     status=Status.SOLVED, solver="warmup")
    for coulomb in (True, False):
        step = SolvedStep(program, data, point, coulomb)
        try:
            dynamics._fused_derivative(step, dynamics.kappa)
        except Exception:  # noqa: BLE001 - e.g. no central point from this start: compiled
            pass
    dynamics.signed_distance_jacobian(x0)
    nx, nu, T = dynamics.nx, dynamics.nu, 2
    eye = np.tile(np.eye(nx), (T + 1, 1, 1))
    d = CostDerivatives(lx=np.zeros((T + 1, nx)), lu=np.zeros((T, nu)), lxx=eye,
                        luu=np.tile(np.eye(nu), (T, 1, 1)), lux=np.zeros((T, nu, nx)))
    backward_pass(eye[:T], np.zeros((T, nx, nu)), d, np.zeros((T, nu)), -np.ones(nu),
                  np.ones(nu), 1e-6)
