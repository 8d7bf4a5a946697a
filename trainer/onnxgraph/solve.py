"""Small solves ``A^-1 B`` for the symmetric positive-definite ``A = J Jᵀ + λ I``.

3×3 (position-only): the adjugate, 14 nodes. Row ``i`` of the cofactor
matrix is ``a_{i+1} × a_{i+2}`` (rows of ``A``, indices mod 3), all three at
once from two row rotations; ``A^-1 = Cᵀ / det`` with ``C`` symmetric for a
symmetric ``A`` and ``det = tr(A Cᵀ) / 3``.

Other sizes (6×6, full pose): unrolled Gauss-Jordan. ``A`` is SPD, so
elimination needs no pivoting (as a Cholesky factorisation needs none);
every step is the same seven nodes, vectorised over the batch:

    r   = B[j, :] / B[j, j]               (pivot row, normalised)
    B  -= (B[:, j] - e_j) r               (clears column j, row j becomes r)

on the augmented matrix ``[A | B]``; after ``n`` steps its left block is the
identity and its right block ``A^-1 B``.
"""

from __future__ import annotations

import numpy as np

from .builder import GraphBuilder

__all__ = ["solve_spd"]


def solve_spd(g: GraphBuilder, A: str, B: str, *, n: int, k: int) -> str:
    """``A^-1 B`` for ``A`` ``(N, n, n)`` SPD and ``B`` ``(N, n, k)`` -> ``(N, n, k)``."""
    if n == 3:
        return _adjugate_solve3(g, A, B)
    M = g.op("Concat", A, B, axis=2)  # (N, n, n + k)
    for j in range(n):
        col = g.slice(M, [2], [j], [j + 1])  # (N, n, 1)
        row = g.slice(M, [1], [j], [j + 1])  # (N, 1, n + k)
        piv = g.slice(col, [1], [j], [j + 1])  # (N, 1, 1)
        r = g.op("Div", row, piv)
        e = np.zeros((n, 1))
        e[j] = 1.0
        M = g.op("Sub", M, g.matmul(g.op("Sub", col, g.const(e)), r))
    return g.slice(M, [2], [n], [n + k])


def _adjugate_solve3(g: GraphBuilder, A: str, B: str) -> str:
    up, down = g.ints([1, 2, 0]), g.ints([2, 0, 1])
    R1 = g.op("Gather", A, up, axis=1)  # row i -> a_{i+1}
    R2 = g.op("Gather", A, down, axis=1)  # row i -> a_{i+2}
    C = g.op(
        "Sub",
        g.op("Mul", g.op("Gather", R1, up, axis=2), g.op("Gather", R2, down, axis=2)),
        g.op("Mul", g.op("Gather", R1, down, axis=2), g.op("Gather", R2, up, axis=2)),
    )  # cofactors (N, 3, 3), symmetric
    det = g.op("Mul", g.op("ReduceSum", g.op("Mul", A, C), g.ints([1, 2]), keepdims=1), g.const(1.0 / 3.0))
    return g.op("Div", g.matmul(C, B), det)
