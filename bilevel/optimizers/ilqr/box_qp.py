r"""Projected-Newton box QP (Tassa, Mansard & Todorov 2014, Algorithm 1).

.. math::

    \min_x\; \tfrac12 x^\top H x + g^\top x \quad\text{s.t.}\quad
    \underline x \le x \le \overline x ,

with ``H`` (n, n) symmetric (only its free block needs to be positive definite) and
``g, lower, upper`` (n,). The backward pass solves one per time step for the feedforward
``k_t`` when the control box is active; the Cholesky factor of the free block it returns
gives the feedback on the free controls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dpotrf as potrf
from scipy.linalg.lapack import dpotrs as potrs

__all__ = ["BoxQPResult", "box_qp"]


@dataclass
class BoxQPResult:
    """Result of :func:`box_qp`.

    ``x`` (n,) the solution; ``status`` one of ``"newton"`` (unconstrained optimum feasible),
    ``"small_gradient"``, ``"small_improvement"``, ``"no_descent"`` (Newton direction no longer
    a descent direction: converged to rounding), ``"all_clamped"``, ``"max_iterations"``,
    ``"line_search_failed"``, ``"not_pd"`` (free block of H not positive definite: failure);
    ``chol`` the lower Cholesky factor of ``H[free][:, free]`` (or None); ``free`` (n,) bool.
    """

    x: np.ndarray
    status: str
    chol: np.ndarray | None
    free: np.ndarray

    @property
    def ok(self) -> bool:
        return self.status != "not_pd"


def box_qp(
    H: np.ndarray,
    g: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    x0: np.ndarray | None = None,
    *,
    max_iterations: int = 100,
    min_gradient: float = 1e-8,
    min_relative_improvement: float = 1e-8,
    step_decrease: float = 0.6,
    min_step: float = 1e-22,
    armijo: float = 0.1,
) -> BoxQPResult:
    r"""Projected-Newton solution of ``min 1/2 x'Hx + g'x  s.t.  lower <= x <= upper``.

    Tassa, Mansard & Todorov (2014), Algorithm 1 (``boxQP.m``). At each iteration the
    *clamped* set is ``{i : x_i = lower_i, grad_i > 0} U {i : x_i = upper_i, grad_i < 0}``
    with ``grad = g + H x``; on the free set ``f`` a Newton step
    ``x_f <- -H_ff^{-1} (g + H x_c)_f`` is taken with an Armijo backtracking search on the
    projection ``clip(x + s d)``.

    Parameters
    ----------
    H : ndarray, (n, n)
        Symmetric; only its free block needs to be positive definite.
    g, lower, upper : ndarray, (n,)
        ``lower <= upper``, +-inf allowed.
    x0 : ndarray, (n,), optional
        Warm start (clipped into the box); default 0 clipped.

    Returns
    -------
    BoxQPResult
    """
    n = g.size
    x = np.clip(np.zeros(n) if x0 is None else np.asarray(x0, dtype=float), lower, upper)
    x = np.where(np.isfinite(x), x, 0.0)  # x0 may be nan/inf; clip keeps finite bounds
    x = np.clip(x, lower, upper)

    def value(z):
        return float(z @ g + 0.5 * z @ H @ z)

    val = value(x)
    old_val = np.inf
    chol: np.ndarray | None = None
    clamped_prev: np.ndarray | None = None
    free = np.ones(n, dtype=bool)
    status = "max_iterations"
    for it in range(max_iterations):
        if it > 0 and (old_val - val) < min_relative_improvement * abs(old_val):
            status = "small_improvement"
            break
        old_val = val
        grad = g + H @ x
        clamped = ((x <= lower) & (grad > 0)) | ((x >= upper) & (grad < 0))
        free = ~clamped
        if clamped.all():
            status = "all_clamped"
            break
        if chol is None or clamped_prev is None or np.any(clamped != clamped_prev):
            chol, info = potrf(H[np.ix_(free, free)], lower=1)  # np.linalg.cholesky's LAPACK
            if info != 0:
                return BoxQPResult(x, "not_pd", None, free)
            clamped_prev = clamped
        if np.linalg.norm(grad[free]) < min_gradient:
            status = "small_gradient"
            break
        grad_clamped = g + H @ (x * clamped)
        search = np.zeros(n)
        search[free] = -potrs(chol, grad_clamped[free], lower=1)[0] - x[free]
        sdotg = float(search @ grad)
        if sdotg >= 0:
            # With H_ff positive definite, sdotg = -grad_f' H_ff^{-1} grad_f, so this means
            # grad_f == 0 to rounding: converged (Tassa's code reports it as a failure).
            status = "no_descent"
            break
        step = 1.0
        xc = np.clip(x + step * search, lower, upper)
        vc = value(xc)
        failed = False
        while (vc - val) / (step * sdotg) < armijo:
            step *= step_decrease
            if step < min_step:
                failed = True
                break
            xc = np.clip(x + step * search, lower, upper)
            vc = value(xc)
        if failed:
            status = "line_search_failed"
            break
        x, val = xc, vc
    return BoxQPResult(x, status, chol, free)
