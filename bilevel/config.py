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
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from bilevel.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["Config", "apply_overrides", "default_study_text", "dumps_toml", "load", "resolve"]


class _Table(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


class StudyTable(_Table):
    name: str = "box_rotation"
    goals_deg: list[float] = Field(default_factory=lambda: [10.0, 20.0, 30.0, 40.0])
    contact_models: list[str] = Field(default_factory=lambda: ["point", "fdlc"])
    # optional sweep over contact_model.n_points for models that take it (fdlc)
    n_points: list[int] | None = None
    seed: int = 0

    @field_validator("n_points")
    @classmethod
    def _n_points(cls, v: list[int] | None) -> list[int] | None:
        if v is not None and (not v or any(n < 1 for n in v)):
            raise ValueError("must be a non-empty list of integers >= 1")
        return v

    @field_validator("goals_deg")
    @classmethod
    def _goals(cls, v: list[float]) -> list[float]:
        if not v:
            raise ValueError("needs at least one goal")
        for g in v:
            if not (-180.0 < g < 180.0):
                raise ValueError(f"goal {g} deg is outside (-180, 180)")
        return v

    @field_validator("contact_models")
    @classmethod
    def _models(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("needs at least one contact model")
        return v


class TaskTable(_Table):
    mode: Literal["quasi_dynamic", "dynamic"] = "quasi_dynamic"
    box_side: float = Field(0.02, gt=0)  # paper: a = 0.02 m
    box_mass: float = Field(1.0, gt=0)  # paper: m = 1 kg
    mu_surface: float = Field(1.0, ge=0)  # paper: mu_s = 1.0 (object-surface, at the corners)
    mu_pusher: float = Field(0.5, ge=0)  # paper: mu_p = 0.5 (pusher-object)
    time_step: float = Field(0.05, gt=0)  # paper: h = 0.05 s
    horizon: int = Field(26, ge=1)  # paper: T = 26
    gravity: float = Field(9.81, gt=0)
    pusher_mass: float = Field(10.0, gt=0)  # not in the paper; total, split over the points
    pusher_radius: float = Field(0.001, ge=0)  # not in the paper
    friction_smoothing: float = Field(0.0, ge=0)  # corner speed [m/s] added in the corner cone


class ContactModelTable(BaseModel):
    """``name`` plus the model's own parameters (checked against the model's declaration)."""

    model_config = ConfigDict(extra="allow")
    name: str = "point"
    n_points: int = Field(2, ge=1)  # FDLC: the paper uses N = 2
    width: float = Field(0.005, gt=0)  # paper: d = 0.005 m
    stiffness: float = Field(1000.0, ge=0)  # not in the paper [N/m]
    damping: float = Field(10.0, ge=0)  # not in the paper [N s/m]


class SolverTable(_Table):
    name: str = "clarabel"
    kkt_tolerance: float = Field(1e-10, gt=0)
    settings: dict[str, Any] = Field(default_factory=dict)


class GradientTable(_Table):
    kappa: float = Field(1e-4, ge=0)
    method: Literal["implicit", "finite_difference"] = "implicit"
    fd_step: float = Field(1e-7, gt=0)


class OptimizerTable(BaseModel):
    """``name``, the continuation schedule and the initial guess; every other key is an
    option of the named optimizer, validated through that optimizer's ``options_type`` (for
    ``ilqr``: the frozen pydantic model :class:`bilevel.optimizers.ilqr.ILQROptions`, the one
    place that holds those options' defaults and ranges). The study builds one smoothed
    forward model per distinct ``friction_smoothing_schedule`` value and hands it to the
    optimizer with its stage (``ContinuationStage.dynamics``)."""

    model_config = ConfigDict(extra="allow")
    name: str = "ilqr"
    kappa_schedule: list[float] = Field(default_factory=lambda: [1e-3, 1e-5, 1e-7])
    # corner-speed smoothing of the forward model per stage [m/s]; the last stage is exact
    friction_smoothing_schedule: list[float] = Field(default_factory=lambda: [1e-3, 1e-4, 0.0])
    initial_force: float = 1.0  # total force along +x at the initial guess [N], paper: "equal"

    @field_validator("kappa_schedule")
    @classmethod
    def _kappas(cls, v: list[float]) -> list[float]:
        if not v or any(not (k >= 0) for k in v):
            raise ValueError("must be a non-empty list of values >= 0")
        return v

    @field_validator("friction_smoothing_schedule")
    @classmethod
    def _eps(cls, v: list[float]) -> list[float]:
        if any(not (e >= 0) for e in v):
            raise ValueError("values must be >= 0")
        return v

    def options(self) -> dict[str, Any]:
        """The optimizer's own options (the keys not listed above)."""
        return dict(self.model_extra or {})


class CostTable(_Table):
    state_yaw_weight: float = Field(1.0, ge=0)  # paper: Q = diag(1, 0.1, ...)
    state_pusher_weight: float = Field(0.1, ge=0)
    terminal_yaw_weight: float = Field(1e4, ge=0)  # not in the paper
    terminal_pusher_weight: float = Field(1.0, ge=0)
    control_weight: float = Field(1e-4, ge=0)  # paper's R cannot be used as printed
    sdf_weight: float = Field(1e5, ge=0)  # not in the paper
    yaw_reference: bool = False


class Config(_Table):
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


def _error_from_pydantic(exc: ValidationError) -> ConfigError:
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err["loc"])
    if err["type"] == "extra_forbidden":
        table_path = err["loc"][:-1]
        model: type[BaseModel] = Config
        for part in table_path:
            field = model.model_fields.get(str(part))
            ann = field.annotation if field else None
            if isinstance(ann, type) and issubclass(ann, BaseModel):
                model = ann
        allowed = ", ".join(model.model_fields)
        return ConfigError(loc, f"unknown key; allowed keys: {allowed}")
    msg = err["msg"]
    if "input" in err and err["type"] not in ("missing",):
        msg += f" (got {err['input']!r})"
    return ConfigError(loc, msg)


def _check_contact_model_params(cfg: Config) -> None:
    from contact_models import get_contact_model_class  # registry: built-ins + entry points

    table = cfg.contact_model
    names = set(cfg.study.contact_models) | {table.name}
    declared: set[str] = {"name"} | set(ContactModelTable.model_fields)
    for name in sorted(names):
        try:
            cls = get_contact_model_class(name)
        except LookupError as exc:
            where = "contact_model.name" if name == table.name else "study.contact_models"
            raise ConfigError(where, str(exc)) from None
        declared |= set(getattr(cls, "parameters", ()))
    extra = set(table.model_extra or {})
    unknown = sorted(extra - declared)
    if unknown:
        raise ConfigError(
            f"contact_model.{unknown[0]}",
            f"unknown key; allowed keys: {', '.join(sorted(declared))}",
        )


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
    try:
        cfg = Config.model_validate(dict(config))
    except ValidationError as exc:
        raise _error_from_pydantic(exc) from None
    _check_contact_model_params(cfg)
    _check_plugin_names(cfg)
    return cfg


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
            options_type.from_mapping(extra)
        except ConfigError as exc:
            raise ConfigError(f"optimizer.{exc.field}", str(exc).split(": ", 1)[-1]) from None
        except InvalidInputError as exc:
            raise ConfigError(f"optimizer.{exc.field}", str(exc).split(": ", 1)[-1]) from None
    elif extra:
        raise ConfigError(f"optimizer.{sorted(extra)[0]}", "unknown key for this optimizer")
    smoothing = cfg.optimizer.friction_smoothing_schedule
    if smoothing and len(smoothing) != len(cfg.optimizer.kappa_schedule):
        raise ConfigError(
            "optimizer.friction_smoothing_schedule",
            f"needs one value per kappa_schedule stage ({len(cfg.optimizer.kappa_schedule)}),"
            f" got {len(smoothing)}",
        )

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
    if not path.is_file():
        raise ConfigError("config", f"file not found: {path}")
    try:
        return tomllib.loads(path.read_text())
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


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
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
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
        lines.append("")
        for k, v in nested.items():
            table(f"{prefix}.{k}", v)

    for name, mapping in data.items():
        table(name, mapping)
    return "\n".join(lines)


def default_study_text() -> str:
    """The embedded default study (the paper's), shipped as package data."""
    from importlib import resources

    return resources.files("bilevel").joinpath("studies/box_rotation.toml").read_text()
