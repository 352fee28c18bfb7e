"""Settings of :func:`~bilevel.optimizers.ilqr.ilqr`: one frozen pydantic model.

:class:`ILQROptions` is the single source of the defaults and of the allowed ranges: the
``[optimizer]`` table of a study config is validated through it (the config's
``OptimizerTable`` passes every key it does not own itself to ``ILQROptions.from_mapping``),
and code that calls :func:`ilqr` directly builds it or passes a mapping. A bad value raises
:class:`~bilevel.errors.InvalidInputError` naming the field and the allowed range; an unknown
key raises :class:`~bilevel.errors.ConfigError` listing the known ones.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
)

from bilevel.errors import ConfigError, InvalidInputError

__all__ = ["ILQROptions", "coerce_options"]


def _integer(value: Any) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"must be an integer, got {value!r}")
    return int(value)


def _real(value: Any) -> float:
    if isinstance(value, (bool, np.bool_)) or not isinstance(
        value, (int, float, np.integer, np.floating)
    ):
        raise ValueError(f"must be a number, got {value!r}")
    return float(value)


def _bound(value: Any) -> float | tuple[float, ...]:
    """A number or a non-empty 1-D sequence of numbers (+-inf allowed, NaN not)."""
    if isinstance(value, (bool, np.bool_, str, bytes)):
        raise ValueError(f"must be a number or a 1-D array of numbers, got {value!r}")
    if isinstance(value, (int, float, np.integer, np.floating)):
        if math.isnan(float(value)):
            raise ValueError("must not be NaN")
        return float(value)
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"must be a number or a 1-D array of numbers, got {value!r}") from None
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"must be a number or a non-empty 1-D array, got shape {a.shape}")
    if np.any(np.isnan(a)):
        raise ValueError("must not contain NaN")
    return tuple(float(e) for e in a)


Integer = Annotated[int, BeforeValidator(_integer)]
Real = Annotated[float, BeforeValidator(_real)]
Bound = Annotated[float | tuple[float, ...], BeforeValidator(_bound)]


def _finite(**constraints: Any) -> Any:
    return Field(allow_inf_nan=False, **constraints)


class ILQROptions(BaseModel):
    """Settings of :func:`~bilevel.optimizers.ilqr.ilqr`; a config table ``[optimizer]`` maps
    onto them 1:1 (besides the keys the table owns: ``name``, ``kappa_schedule``,
    ``friction_smoothing_schedule``, ``initial_force``).

    Attributes
    ----------
    max_iterations : int, default 100
        Iteration limit per continuation stage (a stage's ``max_iterations`` overrides it).
    cost_tolerance : float, default 1e-6
        Stop when an accepted step decreases the cost by less than this fraction of it.
    gradient_tolerance : float, default 1e-6
        Stop when ``mean_t max_i |k_{t,i}| / (|u_{t,i}| + 1)`` is below this.
    regularization_min, regularization_max, regularization_init : float
        Levenberg-Marquardt ``mu`` on ``Q_uu``: floor (1e-9), the value above which the solve
        gives up (1e10), and start (1e-6, inside ``[min, max]``).
    regularization_factor : float, default 10.0
        Tassa's ``delta_0`` of the quadratic schedule (Tassa's own value is 1.6).
    line_search : {"interpolating", "backtracking"}, default "interpolating"
        ``backtracking``: the fixed grid ``geomspace(1, line_search_min_step,
        line_search_steps)`` (Tassa's). ``interpolating``: after a rejected trial the next
        step is the minimizer of the parabola through ``J(0)``, ``J'(0)`` and the trial's
        cost, kept in ``[0.1, 0.5]`` times the rejected step (Nocedal & Wright, Sec. 3.5).
    line_search_steps : int, default 4
        The most trials per line search (the grid's size for ``backtracking``).
    line_search_min_step : float, default 1e-3
        Smallest step length tried.
    line_search_first_step : {"previous", "one"}, default "previous"
        Where an ``interpolating`` search starts: ``one`` at 1; ``previous`` at
        ``min(1, line_search_growth * alpha)`` with ``alpha`` the step accepted in the
        previous iteration of the stage (1 at a stage's start and after a rejected
        iteration): on the contact task the step the model allows persists over iterations.
    line_search_growth : float, default 2.0
        See ``line_search_first_step``.
    line_search_armijo : float, default 1e-4
        Accept when ``J - J_new >= line_search_armijo * expected`` (and ``J_new < J``).
    regularization_decrease_step, regularization_decrease_ratio : float, default 0.5, 0.5
        After an accepted step, ``mu`` is decreased only if the step length was at least the
        first and the ratio of actual to expected decrease at least the second; otherwise it
        is kept (0 and 0: always decreased, Tassa's schedule). A short or poorly predicted
        step means the model is trusted too far: decreasing ``mu`` then made the next
        iteration's line search fail (the accept / reject cycles of the old default).
    expected_decrease_stop : bool, default True
        Stop (``"expected_decrease"``, converged) when the model's decrease for the full
        step is below ``cost_tolerance * |J|`` while ``mu`` is small enough for the gradient
        test: the last trial that would have been rejected or accepted for nothing is not
        rolled out.
    intermediate_cost_tolerance : float or None, default 1e-4
        ``cost_tolerance`` of every continuation stage but the last (None: the same as the
        last). An intermediate stage only prepares the next one's warm start.
    stagnation_window : int, default 5
        Stop (``"stagnation"``, not counted as converged) when the cost fell by less than
        ``w * cost_tolerance`` (relative) over the last ``w`` iterations, rejected ones
        included, once the stage has accepted a step (0: off). It is the cost test over a
        window instead of one step: on the non-smooth exact stage, rejected iterations
        between small accepted steps otherwise run on to ``regularization_max``.
    control_lower, control_upper : float or sequence of float, default -50 / +50
        Box on every ``u_t`` (broadcast to ``nu``; +-inf allowed), enforced in the backward
        pass and clipped in every rollout.
    stall_retries : int, default 2
        Restarts of a continuation stage that accepts no step in its first iteration.
    stall_kappa_factor : float, default 10.0
        Factor applied to ``kappa`` at each such restart.

    Notes
    -----
    Why these defaults (measured on the default study, 8 runs, ``bilevel run``): the old
    defaults (``backtracking``, 10 steps, ``one``, decrease steps and ratio 0, no
    expected-decrease stop, intermediate tolerance = ``cost_tolerance``, no stagnation
    window; they reproduce the old results exactly) took 177,501 lower-level solves, 26,710
    for fdlc 20 degrees, and 38% of the iterations accepted no step, each of those costing
    10 rollouts. The defaults here take 42,957 (fdlc 20 degrees: 3,588); every run reaches
    its goal within 0.001 degrees and converges. The effort and travel of the plans move,
    as iLQR lands in other local optima (the README's study table).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_iterations: Integer = Field(100, ge=1)
    cost_tolerance: Real = _finite(default=1e-6, gt=0)
    gradient_tolerance: Real = _finite(default=1e-6, gt=0)
    # min before max before init: each range check below sees the fields it depends on
    regularization_min: Real = _finite(default=1e-9, gt=0)
    regularization_max: Real = _finite(default=1e10)
    regularization_init: Real = _finite(default=1e-6)
    regularization_factor: Real = _finite(default=10.0, gt=1)
    line_search_steps: Integer = Field(4, ge=1)
    line_search_min_step: Real = _finite(default=1e-3, gt=0, le=1)
    line_search_armijo: Real = _finite(default=1e-4, ge=0, lt=1)
    control_lower: Bound = -50.0
    control_upper: Bound = 50.0
    stall_retries: Integer = Field(2, ge=0)
    stall_kappa_factor: Real = _finite(default=10.0, gt=1)
    line_search: Literal["interpolating", "backtracking"] = "interpolating"
    line_search_first_step: Literal["previous", "one"] = "previous"
    line_search_growth: Real = _finite(default=2.0, ge=1)
    regularization_decrease_step: Real = _finite(default=0.5, ge=0, le=1)
    regularization_decrease_ratio: Real = _finite(default=0.5, ge=0, lt=1)
    expected_decrease_stop: bool = True
    intermediate_cost_tolerance: Real | None = _finite(default=1e-4, gt=0)
    stagnation_window: Integer = Field(5, ge=0)

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise _input_error(exc) from None

    @field_validator("regularization_max")
    @classmethod
    def _above_min(cls, v: float, info: ValidationInfo) -> float:
        mu_min = info.data.get("regularization_min")
        if mu_min is not None and not v > mu_min:
            raise ValueError(f"must be > regularization_min ({mu_min:g})")
        return v

    @field_validator("regularization_init")
    @classmethod
    def _inside(cls, v: float, info: ValidationInfo) -> float:
        lo, hi = info.data.get("regularization_min"), info.data.get("regularization_max")
        if lo is not None and hi is not None and not lo <= v <= hi:
            raise ValueError(f"must be in [regularization_min, regularization_max] = "
                             f"[{lo:g}, {hi:g}]")
        return v

    @field_validator("control_lower")
    @classmethod
    def _lower(cls, v: float | tuple[float, ...]) -> float | tuple[float, ...]:
        if np.any(np.atleast_1d(v) == np.inf):
            raise ValueError("must not be +inf")
        return v

    @field_validator("control_upper")
    @classmethod
    def _upper(cls, v: float | tuple[float, ...], info: ValidationInfo):
        hi = np.atleast_1d(v)
        if np.any(hi == -np.inf):
            raise ValueError("must not be -inf")
        lower = info.data.get("control_lower")
        if lower is None:
            return v
        lo = np.atleast_1d(lower)
        if lo.size != hi.size and 1 not in (lo.size, hi.size):
            raise ValueError(f"has {hi.size} entries but control_lower has {lo.size}")
        if not np.all(lo < hi):
            raise ValueError(f"must be > control_lower elementwise, got lower={lower!r}, "
                             f"upper={v!r}")
        return v

    @classmethod
    def from_mapping(
        cls, mapping: Mapping[str, Any], *, ignore: Sequence[str] = ()
    ) -> ILQROptions:
        """Build from a config table; ``ignore`` lists keys handled elsewhere (e.g. ``name``,
        ``kappa_schedule``), which are skipped.

        Raises
        ------
        ConfigError
            An unknown key (the message lists the known ones).
        InvalidInputError
            A value of the wrong type or out of range (the message says the allowed range).
        """
        if not isinstance(mapping, Mapping):
            raise ConfigError("optimizer", f"must be a table, got {type(mapping).__name__}")
        skip = set(ignore)
        return cls(**{str(k): v for k, v in mapping.items() if k not in skip})

    def replace(self, **changes: Any) -> ILQROptions:
        """A copy with ``changes`` applied (validated like the constructor)."""
        return type(self)(**{**self.model_dump(), **changes})

    def control_bounds(self, nu: int) -> tuple[np.ndarray, np.ndarray]:
        """``(lower, upper)`` broadcast to ``(nu,)``."""
        out = []
        for name in ("control_lower", "control_upper"):
            a = np.atleast_1d(np.asarray(getattr(self, name), dtype=float))
            if a.size not in (1, nu):
                raise InvalidInputError(name, f"has {a.size} entries; must be 1 or nu={nu}")
            out.append(np.broadcast_to(a, (nu,)).copy())
        return out[0], out[1]

    def alphas(self) -> np.ndarray:
        """Line-search step lengths, largest first."""
        if self.line_search_steps == 1:
            return np.ones(1)
        return np.geomspace(1.0, self.line_search_min_step, self.line_search_steps)


def _input_error(exc: ValidationError) -> InvalidInputError:
    """The first pydantic error as the project's error type, naming the field."""
    err = exc.errors()[0]
    field = ".".join(str(p) for p in err["loc"]) or "options"
    if err["type"] == "extra_forbidden":
        known = ", ".join(ILQROptions.model_fields)
        return ConfigError(field, f"unknown iLQR option; known: {known}")
    msg = err["msg"].removeprefix("Value error, ")
    if "input" in err and not msg.endswith(f"{err['input']!r}"):
        msg += f" (got {err['input']!r})"
    return InvalidInputError(field, msg)


def coerce_options(options: Any) -> ILQROptions:
    """``None`` (defaults), an :class:`ILQROptions` or a mapping of its fields."""
    if options is None:
        return ILQROptions()
    if isinstance(options, ILQROptions):
        return options
    if isinstance(options, Mapping):
        return ILQROptions.from_mapping(options)
    raise InvalidInputError(
        "options", f"must be ILQROptions, a mapping or None, got {type(options).__name__}"
    )
