"""Which parameters the data can identify: rank analysis of the identification Jacobian.

The Jacobian is column-scaled (every column to unit norm, so metres and
radians compare) and its columns are taken in a priority order. A column
whose component orthogonal to the columns already kept is below ``tol`` is
dropped: it is *redundant* (a combination of kept parameters, which are
named with their coefficients) or, when the column itself is zero,
*unobservable* (it does not change any measurement). Kept columns are
linearly independent, so the least-squares problem on them has a unique
solution; the condition number of the kept, scaled Jacobian is reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Dropped", "RankAnalysis", "analyse_rank"]


@dataclass(frozen=True)
class Dropped:
    name: str
    reason: str  # "unobservable" | "redundant"
    detail: str
    combination: tuple = ()  # ((name, coefficient), ...) for redundant columns


@dataclass(frozen=True)
class RankAnalysis:
    kept: tuple  # indices into the candidate list, in candidate order
    dropped: tuple  # Dropped records
    condition_number: float
    singular_values: np.ndarray  # of the kept, column-scaled Jacobian


def analyse_rank(J, names, order=None, *, tol=1e-6) -> RankAnalysis:
    """Greedy, ordered rank-revealing selection of identifiable columns.

    Parameters
    ----------
    J : ndarray, shape (m, k)
        Weighted (whitened) identification Jacobian of the candidate parameters.
    names : sequence of str, length k
    order : sequence of int, optional
        Priority: earlier columns are kept in preference to later ones that
        they make redundant. Default: the column order.
    tol : float
        Relative norm of the orthogonal component below which a column is
        dropped.
    """
    J = np.asarray(J, dtype=np.float64)
    m, k = J.shape
    order = list(range(k)) if order is None else list(order)
    norms = np.linalg.norm(J, axis=0)
    big = norms.max() if k else 0.0
    Q = np.zeros((m, 0))
    kept: list[int] = []
    dropped: list[Dropped] = []
    for j in order:
        if norms[j] <= 1e-12 * max(big, 1e-300):
            dropped.append(Dropped(names[j], "unobservable", "does not change any measurement in these data"))
            continue
        c = J[:, j] / norms[j]
        r = c - Q @ (Q.T @ c)
        r = r - Q @ (Q.T @ r)  # re-orthogonalise (classical Gram-Schmidt twice)
        nr = np.linalg.norm(r)
        if nr < tol:
            A = J[:, kept] / norms[kept]
            coef, *_ = np.linalg.lstsq(A, c, rcond=None)
            # coefficient in parameter units: d(col j) = sum coef_i * d(col i) * norm_j / norm_i
            scaled = coef * norms[j] / norms[kept]
            top = np.argsort(-np.abs(coef))[:3]
            combo = tuple((names[kept[t]], float(scaled[t])) for t in top if abs(coef[t]) > 1e-3)
            detail = "a change of it is the same as a change of " + (
                ", ".join(f"{n} ({c:+.3g})" for n, c in combo) if combo else "the kept parameters"
            )
            dropped.append(Dropped(names[j], "redundant", detail, combo))
            continue
        Q = np.column_stack([Q, r / nr])
        kept.append(j)
    kept_sorted = tuple(sorted(kept))
    if kept_sorted:
        A = J[:, list(kept_sorted)] / norms[list(kept_sorted)]
        s = np.linalg.svd(A, compute_uv=False)
        cond = float(s[0] / s[-1]) if s[-1] > 0 else float("inf")
    else:
        s, cond = np.zeros(0), float("nan")
    return RankAnalysis(kept=kept_sorted, dropped=tuple(dropped), condition_number=cond, singular_values=s)
