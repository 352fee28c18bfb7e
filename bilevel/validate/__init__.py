"""Independent execution of plans in MuJoCo and the robustness (Monte Carlo) study.

Importing this package does not import MuJoCo or matplotlib; they are loaded when a model
is built or a figure drawn (``pip install 'bilevel[mujoco]'``).

Main entry points
-----------------
:func:`validate`
    Execute every plan of a results directory (nominal and Monte Carlo trials) and write
    ``validation.json``/``.csv``, ``trials/*.npz`` and ``validation.png``.
:func:`point_count_study`
    FDLC plans with N = 2, 3, 4, 8 executed on the same flat pad.
:func:`execute_plan`
    One open-loop execution (admittance or position playback) of a :class:`Plan`.
:func:`build_model`, :func:`build_planar_model`
    The calibrated MuJoCo scenes (box rotation, planar pushing); :func:`scene_for` picks
    a plan's (:mod:`bilevel.validate.scenes`).
:class:`Controller`
    What the execution loop asks for every physics step (:mod:`bilevel.validate.controllers`).
:class:`MPCController`, :class:`MPCSettings`
    Closed-loop execution: receding-horizon replans of the planner's problem from the
    measured state every planner step (:mod:`bilevel.validate.feedback`;
    ``validate(..., controller="mpc")``).
:func:`load_plan`, :func:`load_results`, :func:`constant_push_plan`
    Plan files: validated loading, and synthetic plans for tests.
"""

from bilevel.validate.controllers import ControlInput, Controller, ExecutionContext, OpenLoop
from bilevel.validate.execute import (
    CONTROLLERS,
    AdmittanceGains,
    Execution,
    admittance_gains,
    contact_force_on_box,
    execute_plan,
    make_scene,
    planned_line_angle,
    planned_moment,
)
from bilevel.validate.feedback import MPCController, MPCSettings, measured_state, planner_model
from bilevel.validate.model import (
    PAD_KINDS,
    PAD_YAW,
    BoxSpec,
    ContactCalibration,
    PadSpec,
    PusherSpec,
    SceneModel,
    SimConfig,
    build_mjcf,
    build_model,
    build_planar_mjcf,
    build_planar_model,
    contact_solref,
    support_positions,
)
from bilevel.validate.perturb import (
    PERTURBATION_NAMES,
    Perturbations,
    PerturbationSample,
    parse_perturbations,
)
from bilevel.validate.plans import (
    ContactModelParams,
    Plan,
    PlanError,
    TaskParams,
    constant_push_plan,
    initial_points,
    load_plan,
    load_results,
    plan_from_arrays,
    save_plan,
    write_results_dir,
)
from bilevel.validate.scenes import SCENES, BoxState, Scene, scene_for
from bilevel.validate.study import (
    CONTROLLER_CHOICES,
    MPC_CONTROLLERS,
    PAD_CHOICES,
    POINT_COUNTS,
    SUCCESS_DEG,
    SUCCESS_MM,
    TrialSpec,
    ValidationReport,
    point_count_study,
    run_trial,
    validate,
    validate_plans,
)

__all__ = [
    "CONTROLLERS",
    "CONTROLLER_CHOICES",
    "MPC_CONTROLLERS",
    "PAD_CHOICES",
    "PAD_KINDS",
    "PAD_YAW",
    "PERTURBATION_NAMES",
    "POINT_COUNTS",
    "SCENES",
    "SUCCESS_DEG",
    "SUCCESS_MM",
    "AdmittanceGains",
    "BoxSpec",
    "BoxState",
    "ContactCalibration",
    "ControlInput",
    "Controller",
    "ContactModelParams",
    "Execution",
    "ExecutionContext",
    "MPCController",
    "MPCSettings",
    "OpenLoop",
    "PadSpec",
    "PerturbationSample",
    "Perturbations",
    "Plan",
    "PlanError",
    "PusherSpec",
    "Scene",
    "SceneModel",
    "SimConfig",
    "TaskParams",
    "TrialSpec",
    "ValidationReport",
    "admittance_gains",
    "build_mjcf",
    "build_model",
    "build_planar_mjcf",
    "build_planar_model",
    "constant_push_plan",
    "contact_force_on_box",
    "contact_solref",
    "execute_plan",
    "initial_points",
    "load_plan",
    "load_results",
    "make_scene",
    "measured_state",
    "parse_perturbations",
    "plan_from_arrays",
    "planned_line_angle",
    "planned_moment",
    "planner_model",
    "point_count_study",
    "run_trial",
    "save_plan",
    "scene_for",
    "validate",
    "support_positions",
    "validate_plans",
    "write_results_dir",
]
