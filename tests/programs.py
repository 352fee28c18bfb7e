"""Seeded random cone programs with a known primal-dual solution.

Pick ``x*`` and a strictly complementary pair ``(s*, z*)`` block by block, a positive
definite ``P`` and a random ``A``; then ``b = A x* + s*`` and ``q = -P x* - A' z*`` make
``(x*, s*, z*)`` the unique optimum. Block kinds cover points in cone interiors, at the
apex and on the boundary.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bilevel import ConeProgram

# How a block's (s, z) pair sits: s interior & z = 0; s = 0 (apex) & z interior;
# both on the boundary (s = a (1, u), z = b (1, -u)).
PLACEMENTS = ("s_interior", "apex", "boundary")


@dataclass
class KnownProgram:
    program: ConeProgram
    x: np.ndarray
    s: np.ndarray
    z: np.ndarray
    placements: list[tuple[str, int, str]]


def _pair(rng: np.random.Generator, kind: str, dim: int, placement: str):
    if kind == "zero":
        return np.zeros(dim), rng.normal(size=dim)
    if kind == "nonneg" or dim == 1:  # SOC(1) is the half line
        s, z = np.zeros(dim), np.zeros(dim)
        active = rng.random(dim) < 0.5
        s[~active] = rng.uniform(0.5, 2.0, size=(~active).sum())
        z[active] = rng.uniform(0.5, 2.0, size=active.sum())
        return s, z
    # second-order cone
    tail = rng.normal(size=dim - 1)
    u = tail / np.linalg.norm(tail)
    if placement in ("s_interior", "apex"):
        interior = np.concatenate([[2.0], 0.5 * rng.uniform(0.2, 1.0) * u])
        interior = interior * rng.uniform(0.5, 2)
        pair = (interior, np.zeros(dim))
        return pair if placement == "s_interior" else pair[::-1]
    a, b = rng.uniform(0.5, 2.0, size=2)
    return a * np.concatenate([[1.0], u]), b * np.concatenate([[1.0], -u])


def random_program(
    seed: int, n: int | None = None, *, polyhedral_only: bool = False
) -> KnownProgram:
    """A program with known solution; cones zero, nonneg and SOC(2..6).

    ``polyhedral_only`` keeps to the cones a QP solver takes exactly: zero, nonneg, SOC(1)
    and three SOC(2) blocks (whose placements then cover one or both of their linear rows
    active).
    """
    rng = np.random.default_rng(seed)
    cones: list[tuple[str, int]] = []
    placements: list[tuple[str, int, str]] = []
    s_parts, z_parts = [], []
    cones.append(("zero", int(rng.integers(1, 3))))
    cones.append(("nonneg", int(rng.integers(1, 4))))
    soc_dims = (1, 2, 2, 2) if polyhedral_only else range(2, 7)
    for dim in soc_dims:
        cones.append(("soc", dim))
    for kind, dim in cones:
        placement = PLACEMENTS[int(rng.integers(0, 3))] if kind == "soc" and dim > 1 else kind
        s, z = _pair(rng, kind, dim, placement)
        s_parts.append(s)
        z_parts.append(z)
        placements.append((kind, dim, placement))
    s, z = np.concatenate(s_parts), np.concatenate(z_parts)
    m = s.size
    # n >= m keeps A of full row rank, so the optimum is primal and dual nondegenerate
    n = n or m + int(rng.integers(0, 4))
    L = rng.normal(size=(n, n))
    P = L @ L.T / n + 0.1 * np.eye(n)
    A = rng.normal(size=(m, n))
    x = rng.normal(size=n)
    b = A @ x + s
    q = -P @ x - A.T @ z
    return KnownProgram(ConeProgram(P, q, A, b, cones), x, s, z, placements)
