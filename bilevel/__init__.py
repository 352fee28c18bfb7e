"""bilevel: trajectory optimization with optimization-based (cone-program) dynamics."""

from bilevel.cone_program import (
    Cone,
    ConeProgram,
    NonnegativeCone,
    SecondOrderCone,
    ZeroCone,
)
from bilevel.errors import (
    BilevelError,
    BilevelWarning,
    BrokenPluginError,
    ConfigError,
    InvalidInputError,
    InvalidProgramError,
    PluginNotFound,
    SolverError,
    SolverNotFound,
)
from bilevel.sensitivity import (
    KKTSystem,
    SolutionAdjoint,
    SolutionDerivative,
    SparseDirections,
    central_point,
    kkt_residual,
    refine,
    solution_adjoint,
    solution_derivative,
)
from bilevel.solution import Solution, Status
from bilevel.solvers import available_solvers, make_backend, solve

__version__ = "0.1.0"


def __getattr__(name: str):
    # the dynamics pull in the config schema and the contact-model plugins, which import
    # bilevel themselves: load them on first use
    if name == "make_dynamics":
        from bilevel.dynamics import make_dynamics

        return make_dynamics
    raise AttributeError(f"module 'bilevel' has no attribute {name!r}")


__all__ = [
    "Cone",
    "ConeProgram",
    "KKTSystem",
    "NonnegativeCone",
    "SecondOrderCone",
    "Solution",
    "SolutionAdjoint",
    "SolutionDerivative",
    "SparseDirections",
    "Status",
    "ZeroCone",
    "available_solvers",
    "central_point",
    "kkt_residual",
    "make_backend",
    "make_dynamics",
    "refine",
    "solution_adjoint",
    "solution_derivative",
    "solve",
    "BilevelError",
    "BilevelWarning",
    "BrokenPluginError",
    "ConfigError",
    "InvalidInputError",
    "InvalidProgramError",
    "PluginNotFound",
    "SolverError",
    "SolverNotFound",
    "__version__",
]
