r"""One MuJoCo scene per task, behind one interface: what :func:`execute_plan` needs.

A :class:`Scene` knows how its task's box sits in MuJoCo: it builds the compiled model
from the (perturbed) specs, puts the box and the pusher at a plan's initial state, reads
the box's state back, and says how the planned pusher path moves when the executed box is
larger or smaller than the planned one (touch-off). The pusher, its pad, the controllers
and the execution loop are shared (:mod:`bilevel.validate.execute`).

``box_rotation``
    :func:`bilevel.validate.model.build_model`: the box on a hinge whose dry friction is the
    planner's corner-friction torque limit.
``planar_push``
    :func:`bilevel.validate.model.build_planar_model`: a free box on the floor (slides x,
    y, z and a yaw hinge), four support spheres with elliptic friction cones placed for
    the plan's support model (corners, or the ellipsoid's radius ``c``).

Register a new task's scene in :data:`SCENES` (``task_name -> Scene``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from bilevel.errors import InvalidInputError
from bilevel.validate.model import (
    BoxSpec,
    PadSpec,
    PusherSpec,
    SceneModel,
    SimConfig,
    build_model,
    build_planar_model,
)
from bilevel.validate.plans import Plan

__all__ = ["SCENES", "BoxRotationScene", "BoxState", "PlanarPushScene", "Scene", "scene_for"]


@dataclass(frozen=True)
class BoxState:
    """The box's planar state read from MuJoCo: centre (m), yaw (rad) and their rates."""

    position: np.ndarray  # (2,)
    yaw: float
    velocity: np.ndarray  # (2,)
    yaw_rate: float


class Scene:
    """Base class of a task's MuJoCo scene (module docstring)."""

    task_name: ClassVar[str] = ""

    def build(self, plan: Plan, box: BoxSpec, pusher: PusherSpec, pad: PadSpec,
              sim: SimConfig, actuation: str) -> SceneModel:
        """The compiled, calibrated scene for ``plan`` with these (perturbed) specs."""
        raise NotImplementedError

    def set_initial_state(self, scene: SceneModel, data: Any, plan: Plan) -> None:
        """Put the box at the plan's initial state (the pusher is set by the caller)."""
        raise NotImplementedError

    def read(self, scene: SceneModel, data: Any) -> BoxState:
        """The box's state in ``data``."""
        raise NotImplementedError

    def touch_off(self, plan: Plan, dx: float) -> np.ndarray:
        """(T+1, 2) shift of the planned pusher path when the executed box's faces lie
        ``dx`` further in than planned (``dx = (a_plan - a_exec) / 2``)."""
        raise NotImplementedError


class BoxRotationScene(Scene):
    """The box-rotation scene: a box on a hinge at the origin."""

    task_name = "box_rotation"

    def build(self, plan, box, pusher, pad, sim, actuation):
        return build_model(box, pusher, pad, sim, actuation)

    def set_initial_state(self, scene, data, plan):
        data.qpos[scene.yaw_qpos] = plan.yaw[0]
        data.qvel[scene.yaw_qpos] = plan.yaw_rate0

    def read(self, scene, data):
        return BoxState(np.zeros(2), float(data.qpos[scene.yaw_qpos]), np.zeros(2),
                        float(data.qvel[scene.yaw_qpos]))

    def touch_off(self, plan, dx):
        # the pusher starts on the left face, which moves along x
        return np.tile([dx, 0.0], (plan.horizon + 1, 1))


class PlanarPushScene(Scene):
    """The planar-push scene: a free box on the floor (module docstring)."""

    task_name = "planar_push"

    def build(self, plan, box, pusher, pad, sim, actuation):
        support = str(plan.meta.get("task", {}).get("support_friction", "ellipsoid"))
        return build_planar_model(box, pusher, pad, sim, actuation, support)

    def set_initial_state(self, scene, data, plan):
        i, j = scene.position_qpos
        data.qpos[[i, j]] = plan.position[0]
        data.qpos[scene.yaw_qpos] = plan.yaw[0]
        data.qvel[[i, j]] = plan.box_velocity0
        data.qvel[scene.yaw_qpos] = plan.yaw_rate0
        # start on the floor's static sink, so that the weight is carried from t = 0
        cal = scene.support_calibration
        data.qpos[2] = -scene.box.mass * scene.box.gravity / cal.stiffness

    def read(self, scene, data):
        i, j = scene.position_qpos
        return BoxState(np.array(data.qpos[[i, j]]), float(data.qpos[scene.yaw_qpos]),
                        np.array(data.qvel[[i, j]]), float(data.qvel[scene.yaw_qpos]))

    def touch_off(self, plan, dx):
        # along the planned contact's inward normal, which turns with the box and changes
        # face when the pusher goes round a corner
        normal = plan.contact_normal_world
        return dx * np.vstack([normal, normal[-1:]])


#: task name -> its scene
SCENES: dict[str, Scene] = {s.task_name: s for s in (BoxRotationScene(), PlanarPushScene())}


def scene_for(plan: Plan) -> Scene:
    """The scene of a plan's task; an unknown task names the available ones."""
    scene = SCENES.get(plan.task_name)
    if scene is None:
        raise InvalidInputError("task_name", f"no MuJoCo scene for task {plan.task_name!r}; "
                                f"available: {', '.join(SCENES)}")
    return scene

