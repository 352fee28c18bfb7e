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
    central_point,
    kkt_residual,
    refine,
    solution_adjoint,
    solution_derivative,
)
from bilevel.solution import Solution, Status
from bilevel.solvers import available_solvers, make_backend, solve

__version__ = "0.1.0"

__all__ = [
    "Cone",
    "ConeProgram",
    "KKTSystem",
    "NonnegativeCone",
    "SecondOrderCone",
    "Solution",
    "SolutionAdjoint",
    "SolutionDerivative",
    "Status",
    "ZeroCone",
    "available_solvers",
    "central_point",
    "kkt_residual",
    "make_backend",
    "refine",
    "solution_adjoint",
    "solution_derivative",
    "solve",
    "BilevelError",
    "ConfigError",
    "InvalidInputError",
    "InvalidProgramError",
    "PluginNotFound",
    "SolverError",
    "SolverNotFound",
    "__version__",
]
