"""A lineax solver for full-rank least squares with a handful of unknowns (the pose's 6).

Normal equations, G = A^T A by one product, then G's Cholesky factor and the two triangular
solves written out entry by entry. Under vmap over a batch of images every entry becomes one
elementwise operation across the batch, which XLA fuses; `lx.Normal(lx.Cholesky())` instead
calls LAPACK (potrf, then two trsm) once per 6 x 6 matrix, with transposes around the calls:
~0.8 ms per LM step on a 2000-image batch against ~0.2 ms (measured on this 2-core CPU).
"""

from __future__ import annotations

from typing import Any

import equinox.internal as eqxi
import jax.numpy as jnp
import lineax as lx
from jaxtyping import Array, Float
from lineax.internal import (
    pack_structures,
    ravel_vector,
    transpose_packed_structures,
    unravel_solution,
)

Factor = tuple[tuple[Float[Array, ""], ...], ...]  # row i holds L[i, 0..i]


def cholesky_entries(G: Float[Array, "n n"]) -> Factor:
    """The lower Cholesky factor of the symmetric positive definite G, row by row."""
    n = G.shape[0]
    L: list[list[Float[Array, ""]]] = []
    for i in range(n):
        row = []
        for j in range(i + 1):
            Lj = row if j == i else L[j]
            s = G[i, j] - sum(row[k] * Lj[k] for k in range(j))
            row.append(jnp.sqrt(s) if j == i else s / L[j][j])
        L.append(row)
    return tuple(tuple(row) for row in L)


def cho_solve_entries(L: Factor, b: Float[Array, " n"]) -> Float[Array, " n"]:
    """x with L L^T x = b, by forward then back substitution."""
    n = len(L)
    z: list[Float[Array, ""]] = []
    for i in range(n):
        z.append((b[i] - sum(L[i][k] * z[k] for k in range(i))) / L[i][i])
    x: list[Float[Array, ""]] = [None] * n  # type: ignore[list-item]
    for i in reversed(range(n)):
        x[i] = (z[i] - sum(L[k][i] * x[k] for k in range(i + 1, n))) / L[i][i]
    return jnp.stack(x)


class NormalCholesky(lx.AbstractLinearSolver):
    """Least squares (tall A) or minimum norm (wide A) through A's Gram matrix, whose
    Cholesky factor is unrolled: for operators with few columns (or rows), vmapped."""

    def init(self, operator: lx.AbstractLinearOperator, options: dict[str, Any]):
        del options
        A = operator.as_matrix()
        tall = A.shape[0] >= A.shape[1]
        G = A.T @ A if tall else A @ A.T
        return A, cholesky_entries(G), eqxi.Static(tall), pack_structures(operator)

    def compute(self, state, vector, options: dict[str, Any]):
        del options
        A, L, tall, structures = state
        b = ravel_vector(vector, structures)
        x = cho_solve_entries(L, A.T @ b) if tall.value else A.T @ cho_solve_entries(L, b)
        return unravel_solution(x, structures), lx.RESULTS.successful, {}

    def transpose(self, state, options: dict[str, Any]):
        # A^T has the same Gram matrix as A (A^T A for a tall A is the wide A^T's A^T (A^T)^T).
        A, L, tall, structures = state
        return (A.T, L, eqxi.Static(not tall.value), transpose_packed_structures(structures)), options

    def conj(self, state, options: dict[str, Any]):
        A, L, tall, structures = state
        return (A.conj(), tuple(tuple(v.conj() for v in row) for row in L), tall, structures), options

    def assume_full_rank(self) -> bool:
        return True
