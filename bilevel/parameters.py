r"""Differentiable physical parameters of tasks and contact models, and their derivatives.

A task (:class:`bilevel.tasks.Task`) and a contact model
(:class:`contact_models.ContactModel`) each *declare* the physical parameters of theirs that
a step's cone program depends on smoothly, as :class:`Parameter` entries (the config key,
its table, bounds, unit). ``Task.parameter_derivatives(data, names)`` then gives the data
derivatives ``dP, dq, dA, db`` of the step's program with respect to those parameters as a
:class:`bilevel.SparseDirections` with one direction per name, exactly like the state
derivatives ``Task.data_derivatives``; ``KKTSystem.jacobian`` turns them into ``dx/dtheta``
and ``KKTSystem.adjoint`` contracted with them (:func:`adjoint_gradient`) into the gradient
of a scalar of the solution. :mod:`bilevel.identify` fits parameters to data with them.

A contact model returns the derivatives of its own *pieces* (its coupling ``H_c, f_c`` and
its cone rows ``g + G v``) as :class:`PieceDerivatives`; the task scatters them into the
program by the conventions of :mod:`bilevel.tasks.base`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bilevel.sensitivity import SolutionAdjoint, SparseDirections

__all__ = ["Parameter", "PieceDerivatives", "adjoint_gradient", "concatenate_directions"]


@dataclass(frozen=True)
class Parameter:
    """A differentiable physical parameter.

    Attributes
    ----------
    name : str
        The config key (``[task]`` or ``[contact_model]`` table), e.g. ``"mu_surface"``.
    table : ``"task"`` or ``"contact_model"``
        Where the key lives (and who supplies its derivative).
    lower, upper : float
        Physical bounds (an identification keeps the value inside them).
    unit : str
        SI unit, for reports.
    description : str
        One line, for reports and ``--help``.
    """

    name: str
    table: str
    lower: float = 0.0
    upper: float = math.inf
    unit: str = ""
    description: str = ""

    @property
    def key(self) -> str:
        """The dotted config key, e.g. ``"contact_model.stiffness"``."""
        return f"{self.table}.{self.name}"


@dataclass
class PieceDerivatives:
    """Derivatives of a contact model's pieces with respect to ``p`` of its parameters.

    The last axis of every array is the parameter. ``None`` means the piece does not depend
    on any of them. Local coordinates are those of :class:`contact_models.base.Coupling`
    (``coupling_cols`` index the 2N pusher coordinates) and
    :class:`contact_models.base.ConeRows` (``rows_cols`` index ``q``).

    Attributes
    ----------
    p : int
    coupling_cols : (E, k) int
    dH : (E, k, k, p) or None
        ``d H[e, a, b] / d theta``.
    df : (E, k, p) or None
        ``d f[e, a] / d theta`` (the coupling force).
    rows_cols : (r, k) int
    dG : (r, k, p) or None
        ``d G[r, a] / d theta`` of the cone rows ``g + G v``.
    dg : (r, p) or None
    """

    p: int
    coupling_cols: np.ndarray
    dH: np.ndarray | None
    df: np.ndarray | None
    rows_cols: np.ndarray
    dG: np.ndarray | None
    dg: np.ndarray | None


def _coo(part: tuple[np.ndarray, ...] | None, offset: int):
    if part is None:
        return None
    r, c, k, v = part
    return (np.asarray(r), np.asarray(c), np.asarray(k) + offset, np.asarray(v))


def concatenate_directions(parts: Sequence[SparseDirections], n: int, m: int) -> SparseDirections:
    """One :class:`SparseDirections` with the directions of ``parts`` side by side."""
    p = sum(d.p for d in parts)
    dq = np.zeros((n, p))
    db = np.zeros((m, p))
    dP: list[tuple[np.ndarray, ...]] = []
    dA: list[tuple[np.ndarray, ...]] = []
    offset = 0
    for d in parts:
        if d.dq is not None:
            dq[:, offset : offset + d.p] = d.dq
        if d.db is not None:
            db[:, offset : offset + d.p] = d.db
        for out, part in ((dP, d.dP), (dA, d.dA)):
            shifted = _coo(part, offset)
            if shifted is not None:
                out.append(shifted)
        offset += d.p

    def join(items: list[tuple[np.ndarray, ...]]):
        if not items:
            return None
        return tuple(np.concatenate([it[j] for it in items]) for j in range(4))

    return SparseDirections(p, dP=join(dP), dq=dq, dA=join(dA), db=db)


def adjoint_gradient(adjoint: SolutionAdjoint, directions: SparseDirections) -> np.ndarray:
    r"""``dL/dtheta`` (p,) from the data gradients of a :class:`SolutionAdjoint`.

    .. math::

        \frac{dL}{d\theta_k} = \sum_{ij} \frac{\partial L}{\partial P_{ij}}
        \frac{\partial P_{ij}}{\partial \theta_k} + \frac{\partial L}{\partial q}^\top
        \frac{\partial q}{\partial \theta_k} + \sum_{ij} \frac{\partial L}{\partial A_{ij}}
        \frac{\partial A_{ij}}{\partial \theta_k} + \frac{\partial L}{\partial b}^\top
        \frac{\partial b}{\partial \theta_k}

    (``dP`` lists both triangles, and the adjoint's ``dP`` is the symmetric gradient, so
    the sum over the COO entries is the derivative along the symmetric perturbation).
    """
    p = directions.p
    grad = np.zeros(p)
    if directions.dq is not None:
        grad += adjoint.dq @ np.asarray(directions.dq, dtype=float)
    if directions.db is not None:
        grad += adjoint.db @ np.asarray(directions.db, dtype=float)
    for part, data in ((directions.dP, adjoint.dP), (directions.dA, adjoint.dA)):
        if part is None:
            continue
        r, c, k, v = part
        grad += np.bincount(np.asarray(k, dtype=np.intp), weights=v * data[r, c], minlength=p)
    return grad
