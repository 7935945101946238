"""Cholesky factor and solves of a small symmetric positive definite matrix (the pose's 6 x 6
normal and Newton matrices), written out entry by entry.

Under vmap over a batch of images every entry becomes one elementwise operation across the
batch, which XLA fuses; LAPACK (potrf, then two trsm, as `lx.Normal(lx.Cholesky())` calls)
runs once per 6 x 6 matrix, with transposes around the calls: ~0.8 ms per LM step on a
2000-image batch against ~0.2 ms (measured on this 2-core CPU).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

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
