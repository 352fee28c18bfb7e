r"""MuJoCo model of the box-rotation task, with calibrated contact and friction.

Scene (SI units, world frame = the planner's frame):

* **Box**: a cube of side ``a`` and mass ``m`` centred at the origin on a hinge about +z.
  The table's Coulomb friction at the four corners becomes the hinge's dry friction
  (``frictionloss``) :math:`	au_{\max} = \mu_s m g a / \sqrt 2` (0.1387 N m). MuJoCo's
  friction constraints are soft: with the default settings half the limit creeps the box
  by about 60 deg in one second. The hinge gets ``solimpfriction = 0.9999`` (the hardest
  impedance), a ``solreffriction`` time constant of ``2 dt`` and the noslip post-solver
  (``noslip_iterations = 20``), which re-solves the friction rows without regularisation:
  at 0.5x, 0.9x and 0.99x the limit the box does not move (|yaw| < 1e-13 deg after 1 s);
  at 1.01x and 1.1x it turns as :math:`	frac12 (	au - 	au_{\max}) t^2 / I` (0.1 %).
* **Pusher**: one body on two slide joints (x, y), without rotation unless
  ``SimConfig.pad_yaw = "actuated"`` adds a yaw joint; the pad is ``"point"``, one sphere
  of the planner's pusher radius, or ``"flat"``, 11 spheres of 1 mm radius whose fronts lie
  on a line of width ``w`` (default the plan's d = 5 mm) at the planner's contact plane
  ``x = r`` - a flat, compliant pad.
* **Contact**: explicit pad-box pairs, elliptic cones, friction ``mu_p``. The normal
  stiffness is set in N/m - point 1e5 N/m (0.1 mm at 10 N), flat pad 5e4 N/m in total
  (0.2 mm at 10 N, a GelSight-like gel) - by :func:`contact_solref` instead of MuJoCo's
  default ``solref = (0.02, 1)``, whose stiffness scales with the pusher mass: 0.04 mm at
  10 N for 10 kg, 0.37 mm for 1 kg, 2 mm for 0.1 kg. Noslip does not remove contact
  creep (it freezes the tangential slip velocity the soft solve left), so friction rows
  get ``impratio = 1000`` and a velocity damping of ``1/(2 dt)``: at 3 N tangential over
  10 N normal a sticking pad creeps 0.003 mm/s (10 kg pusher) to 0.06 mm/s (flat pad,
  0.4 kg admittance mass), against 0.24 and 4 mm/s with ``impratio = 10``.

Physics: ``dt = 1 ms`` (50 steps per planner step of 50 ms), ``implicitfast``
integrator, Newton solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bilevel.errors import InvalidInputError
from bilevel.executors import require
from bilevel.tasks.box_rotation import BoxParameters

__all__ = [
    "PAD_KINDS",
    "PAD_YAW",
    "BoxSpec",
    "ContactCalibration",
    "PadSpec",
    "PusherSpec",
    "SceneModel",
    "SimConfig",
    "build_mjcf",
    "build_model",
    "build_planar_mjcf",
    "build_planar_model",
    "contact_solref",
    "import_mujoco",
    "support_positions",
]

PAD_KINDS = ("point", "flat")
PAD_YAW = ("fixed", "actuated")
ACTUATIONS = ("force", "position")
MJ_MINIMP, MJ_MAXIMP = 1e-4, 0.9999


def import_mujoco() -> Any:
    """Import ``mujoco`` or raise a clear error naming the ``bilevel[mujoco]`` extra."""
    return require("mujoco", "mujoco", "MuJoCo validation")


@dataclass(frozen=True)
class SimConfig:
    """Simulation and controller settings (SI units). Defaults are the calibrated ones.

    Attributes
    ----------
    physics_dt : float
        MuJoCo time step (s); the planner step must be an integer multiple.
    point_stiffness : float
        Normal contact stiffness of the point pad (N/m).
    pad_stiffness : float
        Total normal stiffness of the flat pad (N/m), split equally over its spheres.
    pad_spheres : int
        Spheres in the flat pad.
    pad_sphere_radius : float
        Radius of each flat-pad sphere (m).
    pad_width : float or None
        Executed flat-pad width (m); ``None``: the plan's ``contact_model.width`` (or the
        paper's 5 mm for point plans).
    contact_damping_ratio : float
        Damping ratio of the pad's normal damping :math:`B = 2\\zeta\\sqrt{K \\varphi M}`
        (see :class:`ContactCalibration`).
    contact_max_freq : float
        Upper bound of the contact's natural frequency (Hz) for numerical stability.
    impratio : float
        Ratio of frictional to normal constraint impedance (elliptic cones); 1000 keeps a
        sticking pad's creep below about 0.06 mm/s at 3 N tangential over 10 N normal.
    noslip_iterations, solver_iterations : int
        MuJoCo noslip and main solver iterations.
    solver_tolerance : float
        Main solver tolerance.
    position_freq : float
        Natural frequency (Hz) of the position servo with the pusher mass:
        :math:`k_p = M (2\\pi f)^2`, :math:`k_v = 2 \\zeta M (2 \\pi f)`.
    position_damping_ratio : float
        Damping ratio :math:`\\zeta` of the position servo.
    position_feedforward : bool
        Offset the commanded path by the planned force over the servo and contact
        compliance so that the planned force is produced at the planned position.
    reference : {"control", "contact"}
        Admittance force reference: the planned controls :math:`\\sum_i u_i` or the planned
        contact forces on the box.
    admittance_mass, admittance_damping : float or None
        Virtual mass (kg) and damping (N s/m) of the admittance law; ``None``: matched to
        the planner's pusher (see :func:`~bilevel.validate.execute.admittance_gains`).
    admittance_time : float
        Quasi-dynamic plans: virtual mass = damping x this time (s), so that the pusher
        acts as the planner's damper within a fraction of a planner step.
    pad_yaw : {"fixed", "actuated"}
        ``fixed``: the pad only translates (two slide joints). ``actuated`` (default): the
        pad also has a yaw joint about its centre, driven by the planned moment of the point forces
        about their centroid (admittance) or by the planned line angle (position), so that
        a flat pad can reproduce an FDLC force distribution.
    box_damping : float
        Viscous hinge damping (N m s/rad); 0 is the physical box.
    settle_time : float
        Simulated time after the plan (s): admittance reference 0 with braking damping,
        position servo holding the last command; the final yaw is read at its end.
    record_stride : int
        Record every this many physics steps.
    support_stiffness : float
        Planar pushing: total normal stiffness of the box's four support spheres on the
        floor (N/m); 1e5 N/m sinks the 1.05 kg box by 0.1 mm.
    box_linear_damping : float
        Planar pushing: viscous damping of the box's x and y slides (N s/m); 0 is the
        physical box, ``m/h`` (with ``box_damping = I/h``) the quasi-dynamic planner's.
    """

    physics_dt: float = 1e-3
    point_stiffness: float = 1e5
    pad_stiffness: float = 5e4
    pad_spheres: int = 11
    pad_sphere_radius: float = 1e-3
    pad_width: float | None = None
    contact_damping_ratio: float = 1.0
    contact_max_freq: float = 50.0
    impratio: float = 1000.0
    noslip_iterations: int = 20
    solver_iterations: int = 100
    solver_tolerance: float = 1e-10
    position_freq: float = 50.0
    position_damping_ratio: float = 1.0
    position_feedforward: bool = True
    reference: str = "control"
    admittance_mass: float | None = None
    admittance_damping: float | None = None
    admittance_time: float = 2e-3
    pad_yaw: str = "actuated"
    box_damping: float = 0.0
    settle_time: float = 0.25
    record_stride: int = 10
    support_stiffness: float = 1e5
    box_linear_damping: float = 0.0

    def __post_init__(self) -> None:
        positive = ("physics_dt", "admittance_time", "point_stiffness", "pad_stiffness",
                    "support_stiffness",
                    "pad_sphere_radius", "contact_damping_ratio", "contact_max_freq",
                    "impratio", "position_freq", "position_damping_ratio", "solver_tolerance")
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 \
                    or not math.isfinite(v):
                raise InvalidInputError(f"sim.{name}", f"must be a positive number, got {v!r}")
        for name in ("admittance_mass", "pad_width"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and v > 0):
                raise InvalidInputError(f"sim.{name}", f"must be None or > 0, got {v!r}")
        for name in ("admittance_damping", "box_damping", "box_linear_damping", "settle_time"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float)) and v >= 0):
                raise InvalidInputError(f"sim.{name}", f"must be >= 0, got {v!r}")
        for name in ("pad_spheres", "noslip_iterations", "solver_iterations", "record_stride"):
            v = getattr(self, name)
            lo = 0 if name == "noslip_iterations" else 1
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise InvalidInputError(f"sim.{name}", f"must be an integer >= {lo}, got {v!r}")
        if self.pad_yaw not in PAD_YAW:
            raise InvalidInputError("sim.pad_yaw", f"unknown pad_yaw {self.pad_yaw!r}; "
                                    f"allowed: {', '.join(PAD_YAW)}")
        if self.reference not in ("control", "contact"):
            raise InvalidInputError("sim.reference", f"unknown reference {self.reference!r}; "
                                    "allowed: control, contact")

    def with_(self, **changes: Any) -> SimConfig:
        return replace(self, **changes)


@dataclass(frozen=True)
class BoxSpec:
    """The box: side (m), mass (kg), surface friction, gravity (m/s^2), hinge damping."""

    side: float = 0.02
    mass: float = 1.0
    mu_surface: float = 1.0
    gravity: float = 9.81
    damping: float = 0.0

    @property
    def friction_torque(self) -> float:
        """:math:`\\tau_{\\max} = \\mu_s m g a / \\sqrt 2` (N m), as the planner computes it."""
        return BoxParameters(box_side=self.side, box_mass=self.mass, mu_surface=self.mu_surface,
                             gravity=self.gravity).friction_torque_limit


@dataclass(frozen=True)
class PusherSpec:
    """The pusher body.

    Attributes
    ----------
    mass : float
        Mass (kg); under admittance control the virtual mass.
    radius : float
        Radius of its contact surface (m): the planner's pusher radius.
    damping : float
        Viscous damping of each slide joint (N s/m); under admittance the virtual damping.
    yaw : bool
        Give the pad a yaw joint about its centre (``SimConfig.pad_yaw = "actuated"``).
    inertia : float
        Yaw inertia (kg m^2); only used with ``yaw``.
    yaw_damping : float
        Viscous damping of the yaw joint (N m s/rad).
    """

    mass: float = 1.0
    radius: float = 0.001
    damping: float = 0.0
    yaw: bool = False
    inertia: float = 1e-6
    yaw_damping: float = 0.0


@dataclass(frozen=True)
class PadSpec:
    """Pad geometry and stiffness.

    Attributes
    ----------
    kind : {"point", "flat"}
        One sphere of radius ``radius`` (``point``), or ``n_spheres`` spheres of radius
        ``sphere_radius`` with fronts on the line ``x = radius`` (pusher frame) spanning
        ``width`` (``flat``).
    stiffness : float
        Total normal stiffness (N/m), split equally over the spheres.
    offset : float
        Lateral (y) offset of the pad on the pusher (m): pad position error.
    mu : float
        Pad-box friction coefficient.
    """

    kind: str = "point"
    width: float = 0.005
    radius: float = 0.001
    n_spheres: int = 11
    sphere_radius: float = 1e-3
    stiffness: float = 1e5
    offset: float = 0.0
    mu: float = 0.5

    def __post_init__(self) -> None:
        if self.kind not in PAD_KINDS:
            raise InvalidInputError("pad", f"unknown pad {self.kind!r}; allowed: "
                                    f"{', '.join(PAD_KINDS)}")

    def sphere_positions(self) -> np.ndarray:
        """Sphere centres (n, 2) in the pusher frame."""
        if self.kind == "point":
            return np.array([[0.0, self.offset]])
        n = self.n_spheres
        ys = np.zeros(1) if n == 1 else np.linspace(-self.width / 2, self.width / 2, n)
        x = self.radius - self.sphere_radius
        return np.stack([np.full(n, x), ys + self.offset], axis=1)

    @property
    def geom_radius(self) -> float:
        return max(self.radius, 1e-4) if self.kind == "point" else self.sphere_radius

    @property
    def count(self) -> int:
        return 1 if self.kind == "point" else self.n_spheres


@dataclass(frozen=True)
class ContactCalibration:
    """MuJoCo parameters that realise a pad's normal stiffness and damping in SI units.

    A pad of ``n`` spheres has total stiffness :math:`K` (N/m) and damping :math:`B`
    (N s/m), :math:`K/n` and :math:`B/n` per sphere. With a constant impedance :math:`d`
    (``solimp = (d, d, ...)``) and direct ``solref = (-k, -b)``, MuJoCo's soft contact row
    reaches, in steady state, :math:`R f = -b\\,\\dot\\delta - k\\,\\delta` with
    :math:`R = w (1 - d)/d` and :math:`w` the row's inverse weight (``body_invweight0`` of
    pusher plus box, about :math:`1/M`). Hence, per sphere,

    .. math:: k = \\frac{K}{n} (1 - d)\\, w, \\qquad b = \\frac{B}{n} (1 - d)\\, w,

    which makes :math:`f = (K/n)\\,\\delta + (B/n)\\,\\dot\\delta` exact in steady state,
    whatever :math:`d`. The impedance only sets the dynamics: the lumped normal mode of
    ``n`` rows moves as if the pusher mass were inflated by
    :math:`\\varphi = 1 + n d / (1 - d)`. :func:`contact_solref` picks
    :math:`\\varphi = \\max(1.25, K w / \\omega_{\\max}^2)`, i.e. at most 25 % inflation unless
    the contact's frequency :math:`\\sqrt{K / (\\varphi M)}` would exceed
    :math:`\\omega_{\\max}` (1 ms steps need :math:`\\omega_{\\max} \\Delta t \\ll 2`), and
    :math:`B = 2 \\zeta \\sqrt{K \\varphi M}` (critically damped for :math:`\\zeta = 1`).

    Friction rows get ``solreffriction = (0, -b_f d)`` (velocity damping
    :math:`b_f = 1/(2 \\Delta t)`) and :math:`R_f = R / \\text{impratio}`; a sticking contact
    then creeps at about :math:`R_f f_t / (n b_f)`.
    """

    stiffness: float
    damping: float
    invweight: float
    n_rows: int
    impedance: float
    inflation: float
    solref: tuple[float, float]
    solimp: tuple[float, float, float, float, float]
    solreffriction: tuple[float, float]

    @property
    def frequency(self) -> float:
        """Natural frequency of the (inflated) contact mode, rad/s."""
        return math.sqrt(self.stiffness * self.invweight / self.inflation)


def contact_solref(
    stiffness: float,
    invweight: float,
    n_rows: int = 1,
    damping_ratio: float = 1.0,
    max_freq: float = 50.0,
    dt: float = 1e-3,
) -> ContactCalibration:
    """MuJoCo ``solref``/``solimp`` for a pad of total normal stiffness ``stiffness`` N/m.

    Parameters
    ----------
    stiffness : float
        Total stiffness K of the pad (N/m), shared by ``n_rows`` contacts.
    invweight : float
        Inverse weight w of one contact's normal row (1/kg), about 1/M.
    n_rows : int
        Spheres (contacts) of the pad.
    damping_ratio : float
        :math:`\\zeta` of the total damping :math:`B = 2\\zeta\\sqrt{K \\varphi / w}`.
    max_freq : float
        :math:`\\omega_{\\max} / 2\\pi` in Hz.
    dt : float
        Physics time step (s), for the friction damping :math:`b_f = 1/(2\\Delta t)`.

    Returns
    -------
    ContactCalibration
        See its docstring for the formulas.
    """
    if not (stiffness > 0 and invweight > 0 and n_rows >= 1):
        raise InvalidInputError("stiffness", f"stiffness ({stiffness}), invweight "
                                f"({invweight}) and n_rows ({n_rows}) must be > 0")
    w = float(invweight)
    omega_max = 2 * math.pi * max_freq
    phi = max(1.25, stiffness * w / omega_max**2)
    ratio = (phi - 1.0) / n_rows  # d / (1 - d)
    d = min(max(ratio / (1.0 + ratio), MJ_MINIMP), MJ_MAXIMP)
    phi = 1.0 + n_rows * d / (1.0 - d)
    damping = 2.0 * damping_ratio * math.sqrt(stiffness * phi / w)
    k = stiffness / n_rows * (1.0 - d) * w
    b = damping / n_rows * (1.0 - d) * w
    b_f = 0.5 / dt
    return ContactCalibration(
        stiffness=float(stiffness), damping=float(damping), invweight=w, n_rows=int(n_rows),
        impedance=float(d), inflation=float(phi), solref=(-k, -b),
        solimp=(d, d, 0.001, 0.5, 2.0), solreffriction=(0.0, -b_f * d),
    )


def _f(x: float) -> str:
    return f"{float(x):.12g}"


def _pusher_xml(
    pusher: PusherSpec, pad: PadSpec, actuation: str, kp: float, kv: float, kp_yaw: float,
    kv_yaw: float, z: float = 0.0,
) -> tuple[str, str, str]:
    """MJCF of the pusher body (at height ``z``), its pad-box contact pairs and actuators.

    Joints ``px``, ``py`` (slides) and, with ``pusher.yaw``, ``pyaw`` (pad hinge);
    actuators in the same order: motors (``force``) or position servos with gains ``kp``
    (N/m), ``kv`` (N s/m), ``kp_yaw`` (N m/rad), ``kv_yaw``.
    """
    if actuation not in ACTUATIONS:
        raise InvalidInputError("actuation", f"unknown actuation {actuation!r}; allowed: "
                                f"{', '.join(ACTUATIONS)}")
    geoms, pairs = [], []
    for i, (x, y) in enumerate(pad.sphere_positions()):
        geoms.append(
            f'      <geom name="pad{i}" type="sphere" size="{_f(pad.geom_radius)}" '
            f'pos="{_f(x)} {_f(y)} 0" contype="0" conaffinity="0" rgba="0.2 0.4 0.9 1"/>'
        )
        pairs.append(
            f'    <pair name="c{i}" geom1="pad{i}" geom2="box" condim="3" '
            f'friction="{_f(pad.mu)} {_f(pad.mu)} 0.005 0.0001 0.0001"/>'
        )
    joints = [("px", "fx", "sx", kp, kv), ("py", "fy", "sy", kp, kv)]
    if pusher.yaw:
        joints.append(("pyaw", "tz", "sz", kp_yaw, kv_yaw))
    if actuation == "force":
        act = "\n".join(f'    <motor name="{f}" joint="{j}" gear="1"/>'
                        for j, f, _, _, _ in joints)
    else:
        act = "\n".join(
            f'    <general name="{n}" joint="{j}" gaintype="fixed" biastype="affine" '
            f'gainprm="{_f(p)}" biasprm="0 {_f(-p)} {_f(-v)}"/>'
            for j, _, n, p, v in joints
        )
    jd = _f(pusher.damping)
    yaw_joint = (f'\n      <joint name="pyaw" type="hinge" axis="0 0 1" '
                 f'damping="{_f(pusher.yaw_damping)}"/>' if pusher.yaw else "")
    inertia = _f(pusher.inertia)
    body = f"""    <body name="pusher" pos="0 0 {_f(z)}">
      <joint name="px" type="slide" axis="1 0 0" damping="{jd}"/>
      <joint name="py" type="slide" axis="0 1 0" damping="{jd}"/>{yaw_joint}
      <inertial pos="0 0 0" mass="{_f(pusher.mass)}"
                diaginertia="{inertia} {inertia} {inertia}"/>
{chr(10).join(geoms)}
    </body>"""
    return body, "\n".join(pairs), act


def _option_xml(sim: SimConfig, gravity: float) -> str:
    """The ``<option>`` element shared by the scenes."""
    return (f'  <option timestep="{_f(sim.physics_dt)}" gravity="0 0 {_f(-gravity)}" '
            f'integrator="implicitfast"\n'
            f'          cone="elliptic" impratio="{_f(sim.impratio)}" solver="Newton"\n'
            f'          iterations="{sim.solver_iterations}" '
            f'tolerance="{_f(sim.solver_tolerance)}"\n'
            f'          noslip_iterations="{sim.noslip_iterations}"/>')


def build_mjcf(
    box: BoxSpec, pusher: PusherSpec, pad: PadSpec, sim: SimConfig, actuation: str = "force",
    kp: float = 0.0, kv: float = 0.0, kp_yaw: float = 0.0, kv_yaw: float = 0.0,
) -> str:
    """MJCF text of the box-rotation scene (contact ``solref``/``solimp`` are set by
    :func:`build_model`).

    Joints: ``yaw`` (box hinge, qpos 0), ``px``, ``py`` (pusher slides, qpos 1-2) and, with
    ``pusher.yaw``, ``pyaw`` (pad hinge, qpos 3). Actuators in the same order.

    Parameters
    ----------
    actuation : {"force", "position"}
        ``force``: motors (admittance); ``position``: position servos with gains ``kp``
        (N/m), ``kv`` (N s/m) and, for the pad yaw, ``kp_yaw`` (N m/rad), ``kv_yaw``.
    """
    h = box.side / 2
    dt = sim.physics_dt
    body, pairs, act = _pusher_xml(pusher, pad, actuation, kp, kv, kp_yaw, kv_yaw)
    return f"""<mujoco model="bilevel_box_rotation">
  <compiler angle="radian" autolimits="true"/>
{_option_xml(sim, box.gravity)}
  <worldbody>
    <body name="box" pos="0 0 0">
      <joint name="yaw" type="hinge" axis="0 0 1" frictionloss="{_f(box.friction_torque)}"
             damping="{_f(box.damping)}" solreffriction="{_f(2 * dt)} 1"
             solimpfriction="0.9999 0.9999 0.001 0.5 2"/>
      <geom name="box" type="box" size="{_f(h)} {_f(h)} {_f(h)}" mass="{_f(box.mass)}"
            contype="0" conaffinity="0" rgba="0.8 0.6 0.3 1"/>
    </body>
{body}
  </worldbody>
  <contact>
{pairs}
  </contact>
  <actuator>
{act}
  </actuator>
</mujoco>
"""


@dataclass
class SceneModel:
    """A compiled scene: the ``MjModel`` plus the indices and calibration used to drive it."""

    model: Any
    box: BoxSpec
    pusher: PusherSpec
    pad: PadSpec
    sim: SimConfig
    actuation: str
    calibration: ContactCalibration
    kp: float = 0.0
    kv: float = 0.0
    kp_yaw: float = 0.0
    kv_yaw: float = 0.0
    xml: str = field(default="", repr=False)
    #: which scene (``"box_rotation"``, ``"planar_push"``) and where its coordinates are
    kind: str = "box_rotation"
    yaw_qpos: int = 0
    position_qpos: tuple[int, int] | None = None  # the box's x, y (a translating box)
    pusher_start: int = 1  # qpos (= dof) index of the pusher's x; y follows, then pad yaw
    support_calibration: ContactCalibration | None = None
    support_positions: np.ndarray | None = None  # (4, 2) box frame, planar pushing

    @property
    def pusher_qpos(self) -> slice:
        return slice(self.pusher_start, self.pusher_start + 2)

    @property
    def pad_yaw_qpos(self) -> int:
        return self.pusher_start + 2


def build_model(
    box: BoxSpec, pusher: PusherSpec, pad: PadSpec, sim: SimConfig | None = None,
    actuation: str = "force",
) -> SceneModel:
    """Compile the scene and calibrate every pad-box contact to ``pad.stiffness`` N/m.

    The position servo (``actuation="position"``) has :math:`k_p = M (2\\pi f)^2` and
    :math:`k_v = 2\\zeta M 2\\pi f` with ``f = sim.position_freq`` (pad yaw: the same with
    the yaw inertia).
    """
    mujoco = import_mujoco()
    sim = sim or SimConfig()
    omega_p = 2 * math.pi * sim.position_freq
    kp = kv = kp_yaw = kv_yaw = 0.0
    if actuation == "position":
        zeta = sim.position_damping_ratio
        kp, kv = pusher.mass * omega_p**2, 2 * zeta * pusher.mass * omega_p
        kp_yaw, kv_yaw = pusher.inertia * omega_p**2, 2 * zeta * pusher.inertia * omega_p
    xml = build_mjcf(box, pusher, pad, sim, actuation, kp, kv, kp_yaw, kv_yaw)
    model = mujoco.MjModel.from_xml_string(xml)
    b_box = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "box")
    b_pusher = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pusher")
    w = float(model.body_invweight0[b_box, 0] + model.body_invweight0[b_pusher, 0])
    cal = contact_solref(pad.stiffness, w, pad.count, sim.contact_damping_ratio,
                         sim.contact_max_freq, sim.physics_dt)
    model.pair_solref[:] = np.asarray(cal.solref)
    model.pair_solimp[:] = np.asarray(cal.solimp)
    model.pair_solreffriction[:] = np.asarray(cal.solreffriction)
    return SceneModel(model=model, box=box, pusher=pusher, pad=pad, sim=sim,
                      actuation=actuation, calibration=cal, kp=kp, kv=kv, kp_yaw=kp_yaw,
                      kv_yaw=kv_yaw, xml=xml)


# ----------------------------------------------------------------------------- planar pushing


def support_positions(side: float, support: str) -> np.ndarray:
    """(4, 2) box-frame positions of the four support spheres.

    ``corners``: the bottom corners ``(+-a/2, +-a/2)``, the planner's corner model.
    ``ellipsoid``: on the diagonals at the distance ``c = (1/A) int |r| dA`` from the centre
    (:func:`bilevel.tasks.planar_push.uniform_pressure_radius`), so that the four-point
    support has the ellipsoidal limit surface's force limit ``mu_s m g`` and moment limit
    ``c mu_s m g``.
    """
    from bilevel.tasks.planar_push import uniform_pressure_radius

    if support == "corners":
        r = side / 2
    elif support == "ellipsoid":
        r = uniform_pressure_radius(side) / math.sqrt(2.0)
    else:
        raise InvalidInputError("support_friction", f"unknown support {support!r}; allowed: "
                                "corners, ellipsoid")
    return np.array([[r, r], [-r, r], [-r, -r], [r, -r]])


def build_planar_mjcf(
    box: BoxSpec, pusher: PusherSpec, pad: PadSpec, sim: SimConfig, supports: np.ndarray,
    actuation: str = "force", kp: float = 0.0, kv: float = 0.0, kp_yaw: float = 0.0,
    kv_yaw: float = 0.0, sphere_radius: float = 1e-3,
) -> str:
    """MJCF text of the planar-push scene: a free box on the floor, the pusher beside it.

    The box (a uniform cube of side ``a``, mass ``m``, yaw inertia ``m a^2 / 6`` like the
    planner's) moves on joints ``bx``, ``by`` (slides with damping
    ``sim.box_linear_damping``, qpos 0-1), ``bz`` (vertical slide, qpos 2: the floor
    carries the weight, so that the friction has a normal force) and ``byaw`` (hinge with
    damping ``box.damping``, qpos 3); it cannot roll or pitch. Four spheres of radius
    ``sphere_radius`` under it at ``supports`` (box frame) touch the floor with elliptic
    friction cones, friction ``mu_s``. The pusher (qpos 4-5, pad yaw 6) is
    :func:`build_mjcf`'s, at the height of the box's centre. Contact ``solref``/``solimp``
    are set by :func:`build_planar_model`.
    """
    h = box.side / 2
    z0 = h + sphere_radius
    m = box.mass
    inertia = _f(m * box.side**2 / 6)  # a uniform cube, about every axis
    body, pairs, act = _pusher_xml(pusher, pad, actuation, kp, kv, kp_yaw, kv_yaw, z=z0)
    spheres = "\n".join(
        f'      <geom name="support{j}" type="sphere" size="{_f(sphere_radius)}" '
        f'pos="{_f(x)} {_f(y)} {_f(-h)}" contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>'
        for j, (x, y) in enumerate(supports))
    mu = _f(box.mu_surface)
    support_pairs = "\n".join(
        f'    <pair name="s{j}" geom1="support{j}" geom2="floor" condim="3" '
        f'friction="{mu} {mu} 0.005 0.0001 0.0001"/>' for j in range(len(supports)))
    return f"""<mujoco model="bilevel_planar_push">
  <compiler angle="radian" autolimits="true"/>
{_option_xml(sim, box.gravity)}
  <worldbody>
    <geom name="floor" type="plane" size="2 2 0.05" contype="0" conaffinity="0"
          rgba="0.9 0.9 0.9 1"/>
    <body name="box" pos="0 0 {_f(z0)}">
      <joint name="bx" type="slide" axis="1 0 0" damping="{_f(sim.box_linear_damping)}"/>
      <joint name="by" type="slide" axis="0 1 0" damping="{_f(sim.box_linear_damping)}"/>
      <joint name="bz" type="slide" axis="0 0 1"/>
      <joint name="byaw" type="hinge" axis="0 0 1" damping="{_f(box.damping)}"/>
      <inertial pos="0 0 0" mass="{_f(m)}" diaginertia="{inertia} {inertia} {inertia}"/>
      <geom name="box" type="box" size="{_f(h)} {_f(h)} {_f(h)}" contype="0"
            conaffinity="0" rgba="0.8 0.6 0.3 1"/>
{spheres}
    </body>
{body}
  </worldbody>
  <contact>
{pairs}
{support_pairs}
  </contact>
  <actuator>
{act}
  </actuator>
</mujoco>
"""


def build_planar_model(
    box: BoxSpec, pusher: PusherSpec, pad: PadSpec, sim: SimConfig | None = None,
    actuation: str = "force", support: str = "corners",
) -> SceneModel:
    """Compile the planar-push scene and calibrate its contacts in SI units.

    Pad-box contacts as in :func:`build_model` (``pad.stiffness`` N/m over the pad's
    spheres, inverse weight of box plus pusher); the four support-floor contacts share
    ``sim.support_stiffness`` N/m with the box's inverse weight (the floor is fixed), with
    the same friction rows (impratio, velocity damping ``1/(2 dt)``, noslip). The supports
    sit where :func:`support_positions` puts them for the plan's ``support`` model.
    """
    mujoco = import_mujoco()
    sim = sim or SimConfig()
    omega_p = 2 * math.pi * sim.position_freq
    kp = kv = kp_yaw = kv_yaw = 0.0
    if actuation == "position":
        zeta = sim.position_damping_ratio
        kp, kv = pusher.mass * omega_p**2, 2 * zeta * pusher.mass * omega_p
        kp_yaw, kv_yaw = pusher.inertia * omega_p**2, 2 * zeta * pusher.inertia * omega_p
    supports = support_positions(box.side, support)
    xml = build_planar_mjcf(box, pusher, pad, sim, supports, actuation, kp, kv, kp_yaw, kv_yaw)
    model = mujoco.MjModel.from_xml_string(xml)
    b_box = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "box")
    b_pusher = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "pusher")
    w_box = float(model.body_invweight0[b_box, 0])
    cal = contact_solref(pad.stiffness, w_box + float(model.body_invweight0[b_pusher, 0]),
                         pad.count, sim.contact_damping_ratio, sim.contact_max_freq,
                         sim.physics_dt)
    cal_s = contact_solref(sim.support_stiffness, w_box, len(supports),
                           sim.contact_damping_ratio, sim.contact_max_freq, sim.physics_dt)
    # by name: MuJoCo orders the pairs by their geoms, not as written
    names = [(f"c{i}", cal) for i in range(pad.count)] + [
        (f"s{j}", cal_s) for j in range(len(supports))]
    for name, c in names:
        k = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_PAIR, name)
        model.pair_solref[k] = np.asarray(c.solref)
        model.pair_solimp[k] = np.asarray(c.solimp)
        model.pair_solreffriction[k] = np.asarray(c.solreffriction)
    return SceneModel(model=model, box=box, pusher=pusher, pad=pad, sim=sim,
                      actuation=actuation, calibration=cal, kp=kp, kv=kv, kp_yaw=kp_yaw,
                      kv_yaw=kv_yaw, xml=xml, kind="planar_push", yaw_qpos=3,
                      position_qpos=(0, 1), pusher_start=4, support_calibration=cal_s,
                      support_positions=supports)
