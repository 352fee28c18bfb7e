"""Upper-level optimizers: a registry (built-in ``ilqr`` + entry-point group
``bilevel.optimizers``) and the shared interfaces in :mod:`bilevel.optimizers.base`.

A registered optimizer is a callable with the signature of :func:`~bilevel.optimizers.ilqr.ilqr`
(a stage of ``schedule`` may carry its own forward model)::

    optimizer(dynamics, cost, x0, u_init, *, schedule=None, options=None, progress=None)
        -> OptimizerResult
"""

from __future__ import annotations

from collections.abc import Callable

from bilevel.optimizers.base import (
    ContinuationStage,
    Cost,
    Dynamics,
    OptimizerResult,
    StageDerivatives,
    StageReport,
)
from bilevel.optimizers.ilqr import ILQROptions, ilqr
from bilevel.registry import Registry

Optimizer = Callable[..., OptimizerResult]

#: The optimizer registry ("optimizer" plugins, entry-point group ``bilevel.optimizers``).
optimizers: Registry[Optimizer] = Registry("optimizer", group="bilevel.optimizers")
optimizers.register("ilqr", ilqr)
# the config validates an optimizer's own [optimizer] keys through its options type
ilqr.options_type = ILQROptions  # type: ignore[attr-defined]


def get_optimizer(name: str) -> Optimizer:
    """The optimizer registered as ``name``; raises :class:`~bilevel.errors.PluginNotFound`."""
    return optimizers.get(name)


__all__ = [
    "ContinuationStage",
    "Cost",
    "Dynamics",
    "ILQROptions",
    "Optimizer",
    "OptimizerResult",
    "StageDerivatives",
    "StageReport",
    "get_optimizer",
    "ilqr",
    "optimizers",
]
