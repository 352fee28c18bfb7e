r"""Pusher controllers of the MuJoCo execution loop.

:func:`bilevel.validate.execute.execute_plan` runs, every physics step,

1. read the state (:class:`ControlInput`: time, planner step, the box's state, the
   pusher's position),
2. compute the pusher command (``controller.command(state)``),
3. apply it (``data.ctrl``),
4. advance the physics one step,

so that a controller sees only :class:`ControlInput` and returns actuator commands: forces
(and the pad-yaw moment) for an admittance scene, positions (and the pad yaw) for a
position scene. The two controllers here are open loop: :class:`OpenLoop` replays commands
computed from the plan before the run (the admittance force reference or the position path,
see :mod:`bilevel.validate.execute`). A closed-loop controller (e.g. MPC) implements the
same ``command`` and ``settle_command`` and is passed to ``execute_plan(controller=...)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from bilevel.validate.scenes import BoxState

if TYPE_CHECKING:
    from bilevel.validate.plans import Plan

__all__ = ["ControlInput", "Controller", "ExecutionContext", "OpenLoop"]


@dataclass(frozen=True)
class ControlInput:
    """What a controller may read before each physics step.

    ``step`` is the planner step (0..T-1), ``substep`` the physics step within it
    (0..n_sub-1); ``index = step * n_sub + substep``.
    """

    time: float
    step: int
    substep: int
    index: int
    box: BoxState
    pusher: np.ndarray  # (2,) pusher body position [m]
    pad_yaw: float  # 0 without a pad-yaw joint
    pusher_velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (2,) [m/s]
    pad_yaw_rate: float = 0.0  # [rad/s], 0 without a pad-yaw joint


@dataclass(frozen=True)
class ExecutionContext:
    """What a controller is told before the first physics step.

    Attributes
    ----------
    plan : Plan
        The plan being executed.
    scene : SceneModel
        The built (perturbed) scene: gains, pad, calibration.
    actuation : {"admittance", "position"}
        What the commands are: forces (and the pad-yaw moment) or positions (and pad yaw).
    n_sub : int
        Physics steps per planner step.
    shift : (T+1, 2) array
        Touch-off shift of the planned pusher path (the pusher starts on the real face).
    """

    plan: Plan
    scene: Any
    actuation: str
    n_sub: int
    shift: np.ndarray


@runtime_checkable
class Controller(Protocol):
    """A pusher controller of the execution loop (module docstring).

    It may also have ``start(context: ExecutionContext) -> None``, called once before the
    first physics step.
    """

    def command(self, state: ControlInput) -> np.ndarray:
        """Actuator commands (n_act,) for the next physics step."""
        ...

    def settle_command(self) -> np.ndarray:
        """Actuator commands held while the scene settles after the plan."""
        ...


class OpenLoop:
    """Replays precomputed actuator commands, one row per physics step of the horizon.

    Parameters
    ----------
    commands : (T n_sub, n_act) array
    hold : (n_act,) array
        The command after the horizon (admittance: zero force; position: the last point).
    """

    def __init__(self, commands: np.ndarray, hold: np.ndarray):
        self.commands = np.asarray(commands, dtype=float)
        self.hold = np.asarray(hold, dtype=float)

    def command(self, state: ControlInput) -> np.ndarray:
        return self.commands[state.index]

    def settle_command(self) -> np.ndarray:
        return self.hold
