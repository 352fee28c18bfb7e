"""Study configuration: schema, defaults, validation, TOML loading and ``--set`` overrides.

A configuration is a nested mapping with the tables ``study``, ``task``, ``contact_model``,
``solver``, ``gradient``, ``optimizer`` and ``cost`` (the TOML study files of
``experiments/``). Every key is optional; :func:`resolve` fills in the defaults and raises a
:class:`~bilevel.errors.ConfigError` naming the field for an unknown key, a wrong type or
a value out of range. Validation is done by pydantic models, one per table.

Defaults marked "paper" are from the paper's Table I; the others fill what it leaves open
(see the README's "Choices" section for the reasons).
"""

from __future__ import annotations

import copy
import dataclasses
import datetime
import inspect
import math
import re
import sys
import textwrap
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    create_model,
    field_validator,
)

from bilevel.errors import ConfigError, InvalidInputError
from bilevel.tasks.base import MAX_HORIZON as _MAX_HORIZON
from bilevel.tasks.base import CostTable, TaskTable

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "Config",
    "annotated_defaults_toml",
    "apply_overrides",
    "default_study_text",
    "dumps_toml",
    "load",
    "resolve",
]


#: The most pusher points any contact model may take from ``contact_model.n_points``.
#: FDLC's spring coupling carries a dense derivative tensor of (2N)^3 doubles per step
#: (64 N^3 bytes: 17 MB at N = 64, but 64 GB at N = 1000), and the step's dense KKT matrix
#: grows as (4N)^2; ``contact_models.FDLC.max_points`` enforces the same bound.
MAX_POINTS = 64
#: The longest horizon: iLQR keeps per-step Jacobians and gains, T (nx^2 + nx nu) doubles
#: (140 MB at T = 1000 with N = 64), and every iteration solves T cone programs.
MAX_HORIZON = _MAX_HORIZON
#: A study name: one path component (it names the default output directory).
_STUDY_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


class _Table(BaseModel):
    # inf and nan are never valid values: every number below has a finite range
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False,
                              allow_inf_nan=False)


def _unique(values: list[Any], what: str) -> list[Any]:
    seen: set[Any] = set()
    for v in values:
        if v in seen:
            raise ValueError(f"{what} {v!r} is listed twice; each run needs its own id")
        seen.add(v)
    return values


# Each Field's description is the comment written next to the key in the annotated default
# study (annotated_defaults_toml); the allowed range is appended from the bounds.
# Ranges of the physical keys were probed with one step and its Jacobians against finite
# differences at the paper's values: outside them, solves fail (KKT residual not reached)
# or the derivatives lose several digits.

class StudyTable(_Table):
    name: str | None = Field(
        None,
        description="study name; the default output directory is results/<name>, so it is "
        "one path component: letters, digits and ._- (first a letter or digit), at most 64 "
        "characters; unset: the task's name")
    goals: list[Any] | None = Field(
        None, min_length=1, max_length=100,
        description="goals in the task's form (box_rotation: goal yaw [deg], planar_push: "
        "[x m, y m, yaw deg]); unset: the task's own; no duplicates")
    goals_deg: list[Annotated[float, Field(gt=-180.0, lt=180.0)]] | None = Field(
        None, min_length=1, max_length=100,
        description="box_rotation's spelling of goals: yaw goals [deg], paper Sec. IV")
    contact_models: list[str] = Field(
        default_factory=lambda: ["point", "fdlc"], min_length=1, max_length=20,
        description="contact models compared; each is run at every goal (contact_model.name, "
        "if given, must be one of them); no duplicates")
    n_points: list[Annotated[int, Field(ge=1, le=MAX_POINTS)]] | None = Field(
        None, min_length=1, max_length=MAX_POINTS,
        description="optional sweep over contact_model.n_points for models that take it "
        "(fdlc), e.g. [2, 3, 4, 8]; unset: contact_model.n_points; no duplicates")
    seed: int = Field(0, ge=0, le=2**63 - 1,
                      description="root seed of the study (64-bit, non-negative)")

    @field_validator("name")
    @classmethod
    def _name(cls, v: str | None) -> str | None:
        if v is not None and not _STUDY_NAME.fullmatch(v):
            raise ValueError("must be one path component of letters, digits and ._- (first a "
                             "letter or digit), at most 64 characters")
        return v

    @field_validator("goals_deg")
    @classmethod
    def _goals(cls, v: list[float] | None) -> list[float] | None:
        return v if v is None else _unique(v, "goal")

    @field_validator("contact_models")
    @classmethod
    def _models(cls, v: list[str]) -> list[str]:
        return _unique(v, "contact model")

    @field_validator("n_points")
    @classmethod
    def _n_points(cls, v: list[int] | None) -> list[int] | None:
        return v if v is None else _unique(v, "n_points")


class ContactModelTable(BaseModel):
    """``name`` plus the model's own parameters (checked against the model's declaration)."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False)
    name: str | None = Field(
        None, description="the model make_dynamics builds; unset: the first of "
        "study.contact_models. A study runs every model of study.contact_models, so a name "
        "given here must be one of them")
    n_points: int = Field(2, ge=1, le=MAX_POINTS,
                          description="pusher points of models that take it (FDLC: N, the paper "
                          "uses 2; ignored by point); the bound keeps the per-step dense "
                          "tensors small")
    width: float = Field(0.005, ge=1e-4, le=1.0,
                         description="pad width d [m], paper Table I; must be below "
                         "task.box_side (the points start on one face)")
    stiffness: float = Field(1000.0, ge=0.0, le=1e6,
                             description="FDLC spring k [N/m]; not in the paper; derivatives "
                             "lose digits above")
    damping: float = Field(10.0, ge=0.0, le=1e4,
                           description="FDLC damper c [N s/m]; not in the paper; derivatives "
                           "lose digits above")


class SolverTable(_Table):
    name: str = Field("clarabel", description="lower-level backend: clarabel, proxsuite, "
                      "qpsolvers:<name>, cvxpy:<SOLVER> (bilevel list shows the installed)")
    kkt_tolerance: float = Field(
        1e-10, ge=1e-14, le=1e-4, description="relative KKT residual a refined solution must "
        "reach to count as solved; below 1e-14 rounding prevents it, above 1e-4 the "
        "derivatives would be taken at inaccurate points")
    settings: dict[str, Any] = Field(
        default_factory=dict, description="backend settings, forwarded and checked by the "
        "backend (e.g. max_iter for clarabel)")
    warm_start: bool = Field(
        True, description="try Newton steps on a step's KKT conditions from a nearby solved "
        "program first (the Coulomb fixed point's previous program, the last solve of the "
        "same time step) and call the backend only where they miss kkt_tolerance; the "
        "answer meets the same tolerance either way")
    warm_steps: int = Field(8, ge=1, le=50, description="Newton steps a warm start may take "
                            "before the backend is called")


class GradientTable(_Table):
    kappa: float = Field(1e-4, ge=0.0, le=1.0,
                         description="complementarity kappa of the Jacobians outside the "
                         "optimizer (check-gradients, make_dynamics); 0 = exact. iLQR uses "
                         "optimizer.kappa_schedule")
    method: Literal["implicit", "finite_difference"] = Field(
        "implicit", description="Jacobians by the implicit-function theorem or by central "
        "finite differences of the step (checked fallback)")
    fd_step: float = Field(1e-7, ge=1e-12, le=1e-2,
                           description="finite-difference step of method = finite_difference")


#: The initial-force scales of the goal retries (``optimizer.goal_retry_force_scales``). On
#: the planar 90 degree turn (FDLC, ``experiments/planar_retry_sweep.py``) one attempt from
#: initial forces 0.7-2.0 reached the goal in 22 of 32 runs; 1.25 and 0.9 in all 8 of theirs.
GOAL_RETRY_FORCE_SCALES = (1.25, 0.9, 1.5, 0.7, 1.1, 2.0, 0.8, 1.75, 0.6, 3.0)


class OptimizerTable(BaseModel):
    """``name``, the continuation schedule and the initial guess; every other key is an
    option of the named optimizer, validated through that optimizer's ``options_type`` (for
    ``ilqr``: the frozen pydantic model :class:`bilevel.optimizers.ilqr.ILQROptions`, the one
    place that holds those options' defaults and ranges). The study builds one smoothed
    forward model per distinct ``friction_smoothing_schedule`` value and hands it to the
    optimizer with its stage (``ContinuationStage.dynamics``)."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False)
    name: str = Field("ilqr", description="upper-level optimizer (bilevel list shows them)")
    kappa_schedule: list[Annotated[float, Field(ge=0.0, le=1.0)]] = Field(
        default_factory=lambda: [1e-3, 1e-5, 1e-5, 1e-7], min_length=1, max_length=20,
        description="continuation: the complementarity kappa of the gradients in each stage")
    friction_smoothing_schedule: list[Annotated[float, Field(ge=0.0, le=1.0)]] = Field(
        default_factory=lambda: [1e-3, 1e-4, 1e-4, 0.0], max_length=20,
        description="corner-speed smoothing eps [m/s] of the forward model per stage (one per "
        "kappa_schedule stage, or empty for none); the last stage should be exact (0)")
    relaxed_contact_schedule: list[bool] | None = Field(
        None, max_length=20,
        description="per stage, whether its forward model uses Anitescu's relaxed pusher cone "
        "instead of the task's contact law (a smoothing: plans from it are refined under the "
        "exact law); unset: every stage but the last two; the last stage must be false")
    initial_force: float = Field(
        1.0, ge=-1e3, le=1e3, description="total force along +x at the initial guess [N], "
        "split equally over the points (the paper: 'same magnitude')")
    goal_retries: int = Field(
        4, ge=0, le=10, description="a plan whose final state misses the task's goal "
        "tolerance is planned again from another initial guess (retry k: initial_force times "
        "goal_retry_force_scales[k-1]; the same schedule), up to this many times; the cheapest "
        "plan that reaches the goal (of all, if none does) is kept and every attempt's solves "
        "count")
    goal_retry_force_scales: list[Annotated[float, Field(gt=0.0, le=100.0)]] = Field(
        default_factory=lambda: list(GOAL_RETRY_FORCE_SCALES), max_length=10,
        description="the initial guess of retry k is initial_force times its k-th entry; at "
        "least goal_retries entries, no duplicates and no 1 (a retry from the first attempt's "
        "guess would repeat it)")

    def options(self) -> dict[str, Any]:
        """The optimizer's own options (the keys not listed above)."""
        return dict(self.model_extra or {})


class Config(_Table):
    """A resolved configuration; ``task`` and ``cost`` hold the configured task's own
    tables (:func:`resolve` validates them with the task's schemas)."""

    study: StudyTable = Field(default_factory=StudyTable)
    task: TaskTable = Field(default_factory=TaskTable)
    contact_model: ContactModelTable = Field(default_factory=ContactModelTable)
    solver: SolverTable = Field(default_factory=SolverTable)
    gradient: GradientTable = Field(default_factory=GradientTable)
    optimizer: OptimizerTable = Field(default_factory=OptimizerTable)
    cost: CostTable = Field(default_factory=CostTable)

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="python")


TABLES = tuple(Config.model_fields)


_CONFIG_MODELS: dict[type, type[Config]] = {}


def config_model(task_cls: Any) -> type[Config]:
    """The :class:`Config` schema of one task: its ``[task]`` and ``[cost]`` tables."""
    model = _CONFIG_MODELS.get(task_cls)
    if model is None:
        name = "Config_" + re.sub(r"\W", "_", task_cls.name)
        model = create_model(
            name, __base__=Config, __module__=__name__,
            task=(task_cls.Table, Field(default_factory=task_cls.Table)),
            cost=(task_cls.CostTable, Field(default_factory=task_cls.CostTable)),
        )
        # reachable by name, so that resolved configs pickle (process pools, Dask)
        globals()[name] = model
        _CONFIG_MODELS[task_cls] = model
    return model


def _error_from_pydantic(exc: ValidationError, root: type[BaseModel]) -> ConfigError:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    if err["type"] == "extra_forbidden":
        table_path = err["loc"][:-1]
        model: type[BaseModel] = root
        for part in table_path:
            field = model.model_fields.get(str(part))
            ann = field.annotation if field else None
            if isinstance(ann, type) and issubclass(ann, BaseModel):
                model = ann
        allowed = ", ".join(model.model_fields)
        return ConfigError(loc, f"unknown key; allowed keys: {allowed}")
    msg = err["msg"].removeprefix("Value error, ")
    if "input" in err and err["type"] not in ("missing",):
        msg += f" (got {err['input']!r})"
    return ConfigError(loc, msg)


def _check_contact_model_params(cfg: Config, where: str) -> None:
    """Every model of the study is registered (``where`` names the key that chose them),
    every extra ``contact_model`` key is a parameter one of them declares, and the pad of
    models that take ``width`` fits on the box face."""
    from contact_models import get_contact_model_class  # registry: built-ins + entry points

    table = cfg.contact_model
    declared: set[str] = {"name"} | set(ContactModelTable.model_fields)
    takes_width = []
    for name in cfg.study.contact_models:
        try:
            cls = get_contact_model_class(name)
        except LookupError as exc:
            raise ConfigError(where, str(exc)) from None
        parameters = set(getattr(cls, "parameters", ()))
        declared |= parameters
        if "width" in parameters:
            takes_width.append(name)
    extra = set(table.model_extra or {})
    unknown = sorted(extra - declared)
    if unknown:
        raise ConfigError(
            f"contact_model.{unknown[0]}",
            f"unknown key; allowed keys: {', '.join(sorted(declared))}",
        )
    box_side = getattr(cfg.task, "box_side", None)
    if takes_width and box_side is not None and not table.width < box_side:
        raise ConfigError(
            "contact_model.width",
            f"{table.width:g} m must be below task.box_side = {box_side:g} m: the "
            f"points of {', '.join(takes_width)} start on one face of the box",
        )


def _task_class(table: Any) -> Any:
    from bilevel.tasks import get_task_class  # registry: built-ins + entry points

    name = table.get("name", "box_rotation") if isinstance(table, Mapping) else "box_rotation"
    if not isinstance(name, str):
        raise ConfigError("task.name", f"must be a string, got {name!r}")
    try:
        return get_task_class(name)
    except LookupError as exc:
        raise ConfigError("task.name", str(exc)) from None


def _resolve_goals(cfg: Config, task_cls: Any) -> None:
    """``study.goals`` in the task's form (from ``goals``, ``goals_deg`` or the default)."""
    study = cfg.study
    if study.goals is not None and study.goals_deg is not None:
        raise ConfigError("study.goals_deg", "give either study.goals or study.goals_deg")
    field, raw = "study.goals", study.goals
    if study.goals_deg is not None:
        field, raw = "study.goals_deg", study.goals_deg
    elif raw is None:
        raw = list(task_cls.default_goals)
    try:
        goals = task_cls.parse_goals(raw, field)
    except InvalidInputError as exc:
        raise ConfigError(exc.field, str(exc).split(": ", 1)[-1]) from None
    study.goals, study.goals_deg = goals, None


def resolve(config: Mapping[str, Any] | Config | None = None) -> Config:
    """Validate ``config`` (every key optional) and return it with defaults filled in.

    Raises
    ------
    ConfigError
        Unknown table or key (naming the allowed ones), wrong type, or value out of range.
    """
    if isinstance(config, Config):
        return config
    config = {} if config is None else config
    if not isinstance(config, Mapping):
        raise ConfigError("config", f"must be a mapping of tables, got {type(config).__name__}")
    for table, value in config.items():
        if table not in TABLES:
            raise ConfigError(str(table), f"unknown table; allowed tables: {', '.join(TABLES)}")
        if not isinstance(value, Mapping):
            raise ConfigError(str(table), f"must be a table, got {type(value).__name__}")
    task_cls = _task_class(config.get("task", {}))
    root = config_model(task_cls)
    try:
        cfg = root.model_validate(dict(config))
    except ValidationError as exc:
        raise _error_from_pydantic(exc, root) from None
    _resolve_goals(cfg, task_cls)
    if cfg.study.name is None:
        cfg.study.name = task_cls.name
    _check_contact_model_params(cfg, _check_model_name(cfg))
    _check_plugin_names(cfg)
    return cfg


def _check_model_name(cfg: Config) -> str:
    """``contact_model.name`` and ``study.contact_models`` agree (see the field): a name
    given alone makes a one-model study, a list given alone names the first model. Returns
    the key that chose the models."""
    models = cfg.study.contact_models
    name = cfg.contact_model.name
    if name is None:
        cfg.contact_model.name = models[0]
        return "study.contact_models"
    if "contact_models" not in cfg.study.model_fields_set:
        cfg.study.contact_models = [name]
        return "contact_model.name"
    if name not in models:
        from contact_models import get_contact_model_class

        try:
            get_contact_model_class(name)
        except LookupError as exc:  # an unknown name: list the registered ones
            raise ConfigError("contact_model.name", str(exc)) from None
        raise ConfigError(
            "contact_model.name",
            f"{name!r} is not in study.contact_models = {models}: a study runs the models of "
            "study.contact_models; name one of them here or leave contact_model.name out")
    return "study.contact_models"


def _check_plugin_names(cfg: Config) -> None:
    from bilevel.errors import InvalidInputError, PluginNotFound
    from bilevel.optimizers import get_optimizer
    from bilevel.solvers import available_solvers, backends

    try:
        optimizer = get_optimizer(cfg.optimizer.name)
    except PluginNotFound as exc:
        raise ConfigError("optimizer.name", str(exc)) from None
    options_type = getattr(optimizer, "options_type", None)
    extra = cfg.optimizer.options()
    if options_type is not None:
        try:
            options = options_type.from_mapping(extra)
        except ConfigError as exc:
            raise ConfigError(f"optimizer.{exc.field}", str(exc).split(": ", 1)[-1]) from None
        except InvalidInputError as exc:
            raise ConfigError(f"optimizer.{exc.field}", str(exc).split(": ", 1)[-1]) from None
        # the resolved table lists every option, so that config.toml shows them and equal
        # configurations (defaults given or left out) have equal hashes
        if isinstance(options, BaseModel):
            for name, value in options.model_dump().items():
                setattr(cfg.optimizer, name, list(value) if isinstance(value, tuple) else value)
        elif dataclasses.is_dataclass(options):
            for option in dataclasses.fields(options):
                setattr(cfg.optimizer, option.name, getattr(options, option.name))
    elif extra:
        raise ConfigError(f"optimizer.{sorted(extra)[0]}", "unknown key for this optimizer")
    smoothing = cfg.optimizer.friction_smoothing_schedule
    stages = len(cfg.optimizer.kappa_schedule)
    if smoothing and len(smoothing) != stages:
        raise ConfigError(
            "optimizer.friction_smoothing_schedule",
            f"needs one value per kappa_schedule stage ({stages}), got {len(smoothing)}",
        )
    relaxed = cfg.optimizer.relaxed_contact_schedule
    if relaxed is not None:
        if len(relaxed) != stages:
            raise ConfigError(
                "optimizer.relaxed_contact_schedule",
                f"needs one value per kappa_schedule stage ({stages}), got {len(relaxed)}")
        if relaxed[-1]:
            raise ConfigError("optimizer.relaxed_contact_schedule", "the last stage must be "
                              "false: the plan is refined and replayed under the task's law")

    scales = cfg.optimizer.goal_retry_force_scales
    if len(scales) < cfg.optimizer.goal_retries:
        raise ConfigError("optimizer.goal_retry_force_scales",
                          f"needs at least goal_retries ({cfg.optimizer.goal_retries}) entries, "
                          f"got {len(scales)}")
    if len(set(scales)) != len(scales) or 1.0 in scales:
        raise ConfigError("optimizer.goal_retry_force_scales",
                          f"entries must be distinct and not 1 (the first attempt's), got {scales}")

    family = cfg.solver.name.partition(":")[0]
    if family not in backends:
        raise ConfigError(
            "solver.name",
            f"unknown solver {cfg.solver.name!r}; installed: {', '.join(available_solvers())}",
        )


def load(path: str | Path | None = None) -> dict[str, Any]:
    """Read a TOML study file (the embedded default study when ``path`` is None)."""
    if path is None:
        return tomllib.loads(default_study_text())
    path = Path(path)
    if path.is_dir():
        raise ConfigError("config", f"{path} is a directory, not a TOML study file")
    if not path.is_file():
        raise ConfigError("config", f"file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError("config", f"{path} is not UTF-8 text (TOML files are)") from None
    except OSError as exc:
        raise ConfigError("config", f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("config", f"{path} is not valid TOML: {exc}") from None


def apply_overrides(config: Mapping[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``KEY=VALUE`` overrides with dotted keys and TOML values.

    ``study.goals_deg=[20]`` sets a list, ``contact_model.name="fdlc"`` or
    ``contact_model.name=fdlc`` a string (a value that is not valid TOML is taken as a
    string), ``solver.settings.max_iter=50`` a nested key.
    """
    out = copy.deepcopy(dict(config))
    for item in overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError("--set", f"expected KEY=VALUE, got {item!r}")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        parts = key.split(".")
        if len(parts) < 2:
            raise ConfigError(key, "override keys are TABLE.KEY, e.g. study.goals_deg")
        node = out
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(key, f"{part} is not a table")
            node = child
        node[parts[-1]] = value
    return out


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_TOML_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f",
                 "\r": "\\r"}


def _toml_string(text: str) -> str:
    """A TOML basic string: quotes, backslashes and control characters escaped."""
    out = []
    for ch in text:
        if ch in _TOML_ESCAPES:
            out.append(_TOML_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F or 0xD800 <= ord(ch) <= 0xDFFF:
            out.append(f"\\u{ord(ch):04X}" if ord(ch) <= 0xFFFF else f"\\U{ord(ch):08X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(key: Any) -> str:
    key = str(key)
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key)


def _toml_float(value: float) -> str:
    """Text that reads back as exactly ``value``: ``repr`` for moderate magnitudes, otherwise
    the shortest exponent form (``1e-07`` -> ``1e-7``, ``10000000000.0`` -> ``1e10``)."""
    if math.isnan(value):
        return "nan"
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if value == 0 or 1e-3 <= abs(value) < 1e4:
        return repr(value)
    for digits in range(17):
        candidate = f"{value:.{digits}e}"
        if float(candidate) == value:
            mantissa, exponent = candidate.split("e")
            return f"{mantissa}e{int(exponent)}"
    return repr(value)  # pragma: no cover - 17 digits always round-trip


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return _toml_float(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (datetime.datetime, datetime.date, datetime.time)):
        return value.isoformat()
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()
                               if v is not None) + "}"
    raise TypeError(f"cannot write {value!r} to TOML")


def dumps_toml(config: Config | Mapping[str, Any]) -> str:
    """The fully resolved config as TOML text (tables in schema order)."""
    data = config.to_dict() if isinstance(config, Config) else dict(config)
    lines: list[str] = []

    def table(prefix: str, mapping: Mapping[str, Any]) -> None:
        # TOML has no null: an unset optional key (None) is left out, which reads back as None
        scalars = {k: v for k, v in mapping.items()
                   if not isinstance(v, Mapping) and v is not None}
        nested = {k: v for k, v in mapping.items() if isinstance(v, Mapping)}
        lines.append(f"[{prefix}]")
        lines.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars.items())
        lines.append("")
        for k, v in nested.items():
            table(f"{prefix}.{_toml_key(k)}", v)

    for name, mapping in data.items():
        table(name, mapping)
    return "\n".join(lines)


# ----------------------------------------------------------------------------- annotated defaults

_HEADER = """\
# The paper's simulation study (Sec. IV): rotate the box to 10, 20, 30 and 40 degrees with a
# point pusher and with FDLC (N = 2). `bilevel run` with no config runs this study: every key
# at its default, which is what this file spells out.
#
# Every key is optional. This file lists each one with its default, what it means and the
# range validation allows (values outside it are rejected before any solve). The [task] and
# [cost] keys are the box-rotation task's; another task has its own (`bilevel run --set
# task.name=planar_push` runs the same study on the planar-pushing task with its defaults).
# It is generated from the schema and must not be edited by hand:
#
#     python -m bilevel.config > experiments/box_rotation.toml
#
# (tests/test_inputs.py checks that this file reads exactly as that output).
"""


def _number(value: float) -> str:
    return _toml_float(float(value)) if isinstance(value, float) else str(value)


def _bounds_text(metadata: list[Any]) -> str:
    """``[lo, hi]`` / ``(lo, hi)`` / ``>= lo`` from annotated-types bounds, '' if none."""
    lo = hi = None
    flat = []
    for item in metadata:  # Annotated[float, Field(...)] carries a FieldInfo
        flat.extend(getattr(item, "metadata", None) or [item])
    for item in flat:
        for attr, side, closed in (("ge", "lo", True), ("gt", "lo", False),
                                   ("le", "hi", True), ("lt", "hi", False)):
            value = getattr(item, attr, None)
            if value is not None:
                if side == "lo":
                    lo = ("[" if closed else "(", _number(value))
                else:
                    hi = ("]" if closed else ")", _number(value))
    if lo and hi:
        return f"{lo[0]}{lo[1]}, {hi[1]}{hi[0]}"
    if lo:
        return (">= " if lo[0] == "[" else "> ") + lo[1]
    if hi:
        return ("<= " if hi[0] == "]" else "< ") + hi[1]
    return ""


def _range_text(field: Any) -> str:
    """The allowed values of a pydantic field, read from its annotation and bounds."""
    annotation = field.annotation
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    origin = typing.get_origin(annotation)
    if origin is Literal:
        return "one of " + ", ".join(typing.get_args(annotation))
    own = _bounds_text(field.metadata)
    if origin is list or (args and typing.get_origin(args[0]) is list):
        inner = typing.get_args(args[0] if origin is not list else annotation)[0]
        inner_args = typing.get_args(inner)
        element = _bounds_text(list(inner_args[1:])) if inner_args else ""
        lengths = [getattr(m, "min_length", None) for m in field.metadata] + [
            getattr(m, "max_length", None) for m in field.metadata]
        lo = next((v for v in lengths[: len(field.metadata)] if v is not None), 0)
        hi = next((v for v in lengths[len(field.metadata):] if v is not None), None)
        parts = [f"each in {element}" if element else ""]
        if hi is not None:
            parts.append(f"{lo} to {hi} entries")
        return ", ".join(p for p in parts if p)
    return own


def _comment(text: str) -> list[str]:
    return textwrap.wrap(text, width=92, initial_indent="# ", subsequent_indent="# ",
                         break_on_hyphens=False)


def _options_help(options_type: type) -> dict[str, str]:
    """First sentence of each attribute of a NumPy-style ``Attributes`` docstring section."""
    doc = inspect.cleandoc(options_type.__doc__ or "")
    lines = doc.split("\n")
    try:
        start = lines.index("Attributes") + 2
    except ValueError:
        return {}
    out: dict[str, str] = {}
    names: list[str] = []
    for line in lines[start:]:
        if line and not line.startswith(" "):
            if " : " not in line:
                break
            names = [n.strip() for n in line.split(" : ")[0].split(",")]
            for n in names:
                out[n] = ""
        elif line.strip() and names:
            for n in names:
                out[n] = (out[n] + " " + line.strip()).strip()
    for n, text in out.items():
        text = text.replace("``", "")
        out[n] = text.split(". ")[0].rstrip(".")
    return out


#: Keys the task fills in when the study leaves them unset (the annotated file shows them).
_FROM_THE_TASK = {("study", "name"), ("study", "goals")}


def annotated_defaults_toml() -> str:
    """The default study as TOML with every key, its description and its allowed range.

    ``experiments/box_rotation.toml`` is this text (a test compares them), so that the
    documented defaults cannot drift from the schema; the ``[task]`` and ``[cost]`` keys are
    the default task's (box_rotation). The embedded default study
    (``bilevel/studies/box_rotation.toml``) pins none of them, so that
    ``--set task.name=...`` gives another task its own defaults. The optimizer's own options
    (iLQR) are listed with the defaults and the docstring of its ``options_type``; that class
    checks their ranges.
    """
    from bilevel.optimizers import get_optimizer
    from bilevel.tasks import get_task_class

    resolved = resolve({}).to_dict()
    lines = [_HEADER]
    root = config_model(get_task_class("box_rotation"))
    for table_name, table_field in root.model_fields.items():
        model = table_field.annotation
        lines.append(f"[{table_name}]")
        values = resolved[table_name]
        for key, field in model.model_fields.items():
            text = field.description or ""
            allowed = _range_text(field)
            if allowed:
                text += f". Range: {allowed}"
            lines.extend(_comment(text))
            default = field.get_default(call_default_factory=True)
            if (table_name, key) in _FROM_THE_TASK:  # written as the default study runs them
                default = values[key]
            if default is None:
                lines.append(f"# {key} = (unset)")
            else:
                lines.append(f"{_toml_key(key)} = {_toml_value(default)}")
        if table_name == "optimizer":
            optimizer = get_optimizer(values["name"])
            options_type = getattr(optimizer, "options_type", None)
            described = _options_help(options_type) if options_type is not None else {}
            extras = {k: v for k, v in values.items() if k not in model.model_fields}
            if extras:
                lines.extend(_comment(f"options of {values['name']} (checked by "
                                      f"{options_type.__module__}.{options_type.__name__})"))
            previous = None
            for key, value in extras.items():
                text = described.get(key, "")
                if text != previous:  # options documented together get one comment
                    lines.extend(_comment(text))
                previous = text
                lines.append(f"{_toml_key(key)} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def default_study_text() -> str:
    """The embedded default study (the paper's), shipped as package data."""
    from importlib import resources

    return resources.files("bilevel").joinpath("studies/box_rotation.toml").read_text()


if __name__ == "__main__":  # python -m bilevel.config > experiments/box_rotation.toml
    sys.stdout.write(annotated_defaults_toml())
