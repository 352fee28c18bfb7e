"""Monte Carlo perturbations of the executed task (model error between plan and world).

Every trial draws, in this order, from its own seeded generator:

=============  =====================================================  ==========
name           distribution                                           default
=============  =====================================================  ==========
mu_pusher      :math:`\\mu_p \\leftarrow \\mu_p (1 + U(-s, s))`          s = 0.30
mu_surface     :math:`\\mu_s \\leftarrow \\mu_s (1 + U(-s, s))`          s = 0.30
pad_width      :math:`w \\leftarrow w (1 + U(-s, s))` (flat pad)        s = 0.30
pad_offset     lateral pad position error :math:`U(-s, s)` m          s = 0.5 mm
box_size       :math:`a \\leftarrow a (1 + U(-s, s))`                  s = 0.05
force_noise    :math:`\\mathcal N(0, s^2)` N per axis and planner step s = 0.5 N
=============  =====================================================  ==========

The box size changes the face position, the inertia and the friction torque
:math:`\\mu_s m g a/\\sqrt2`; the pusher starts touching the real face (touch-off) and the
position playback is shifted by the same amount. The force noise is a disturbance force on
the pusher held over each planner step (equivalently, force-sensor noise of the admittance
loop).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from bilevel.errors import InvalidInputError

__all__ = ["PERTURBATION_NAMES", "PerturbationSample", "Perturbations", "parse_perturbations"]


@dataclass(frozen=True)
class Perturbations:
    """Magnitudes of the perturbations (see the module table); all zero = nominal."""

    mu_pusher: float = 0.3
    mu_surface: float = 0.3
    pad_width: float = 0.3
    pad_offset: float = 5e-4
    box_size: float = 0.05
    force_noise: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                raise InvalidInputError(f"perturb.{f.name}", f"must be a number >= 0, got {v!r}")
        for name in ("mu_pusher", "mu_surface", "pad_width", "box_size"):
            if getattr(self, name) >= 1:
                raise InvalidInputError(f"perturb.{name}", "relative half-range must be < 1, "
                                        f"got {getattr(self, name)!r}")

    @classmethod
    def none(cls) -> Perturbations:
        """No perturbation: every trial is the nominal execution."""
        return cls(**{f.name: 0.0 for f in fields(cls)})

    @property
    def is_nominal(self) -> bool:
        return all(getattr(self, f.name) == 0 for f in fields(self))

    def sample(self, rng: np.random.Generator, horizon: int) -> PerturbationSample:
        """Draw one trial's perturbation (fixed draw order, see the module docstring)."""
        u = rng.uniform(-1.0, 1.0, size=5)
        noise = rng.standard_normal((horizon, 2)) * self.force_noise
        return PerturbationSample(
            mu_pusher_scale=1.0 + self.mu_pusher * u[0],
            mu_surface_scale=1.0 + self.mu_surface * u[1],
            pad_width_scale=1.0 + self.pad_width * u[2],
            pad_offset=self.pad_offset * u[3],
            box_size_scale=1.0 + self.box_size * u[4],
            force_noise=noise,
        )

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


PERTURBATION_NAMES = tuple(f.name for f in fields(Perturbations))


@dataclass(frozen=True, eq=False)
class PerturbationSample:
    """One trial's draw: multiplicative scales, pad offset (m), force noise (T, 2) in N."""

    mu_pusher_scale: float = 1.0
    mu_surface_scale: float = 1.0
    pad_width_scale: float = 1.0
    pad_offset: float = 0.0
    box_size_scale: float = 1.0
    force_noise: np.ndarray | None = None

    @classmethod
    def nominal(cls) -> PerturbationSample:
        return cls()

    def scalars(self) -> dict[str, float]:
        return {
            "mu_pusher_scale": float(self.mu_pusher_scale),
            "mu_surface_scale": float(self.mu_surface_scale),
            "pad_width_scale": float(self.pad_width_scale),
            "pad_offset": float(self.pad_offset),
            "box_size_scale": float(self.box_size_scale),
        }


def parse_perturbations(
    items: Iterable[str] | Mapping[str, Any] | None, base: Perturbations | None = None
) -> Perturbations:
    """Perturbations from ``["mu_pusher=0.2", ...]`` or a mapping, over ``base``.

    Raises
    ------
    InvalidInputError
        Unknown name (the message lists the allowed ones) or a value that is not a number.
    """
    base = base or Perturbations()
    if items is None:
        return base
    pairs: list[tuple[str, Any]]
    if isinstance(items, Mapping):
        pairs = list(items.items())
    else:
        pairs = []
        for item in items:
            if "=" not in item:
                raise InvalidInputError("perturb", f"expected NAME=VALUE, got {item!r}; names: "
                                        f"{', '.join(PERTURBATION_NAMES)}")
            k, v = item.split("=", 1)
            pairs.append((k.strip(), v.strip()))
    changes: dict[str, float] = {}
    for k, v in pairs:
        if k not in PERTURBATION_NAMES:
            raise InvalidInputError("perturb", f"unknown perturbation {k!r}; allowed: "
                                    f"{', '.join(PERTURBATION_NAMES)}")
        try:
            changes[k] = float(v)
        except (TypeError, ValueError):
            raise InvalidInputError(f"perturb.{k}", f"must be a number, got {v!r}") from None
    return replace(base, **changes)
