"""Closed-form starting points for identification: rigid registration and the anchor.

These give Levenberg–Marquardt a start inside its basin when the unknown
frame is far from the identity (a tracker 3 m away, turned 30 degrees) or
unknown altogether (the anchor of a draw-wire sensor).
"""

from __future__ import annotations

import numpy as np

from runtime.transforms import make_T

__all__ = ["fit_rigid_transform", "fit_anchor"]


def fit_rigid_transform(P_from, P_to, weights=None) -> np.ndarray:
    """Least-squares rigid transform ``T`` with ``P_to ≈ T @ P_from`` (Kabsch / Horn).

    Parameters
    ----------
    P_from, P_to : ndarray, shape (n, 3)
        Corresponding points [m], ``n >= 3`` and not collinear.
    weights : ndarray, shape (n,), optional

    Returns
    -------
    T : ndarray, shape (4, 4)
    """
    A = np.asarray(P_from, dtype=np.float64)
    B = np.asarray(P_to, dtype=np.float64)
    w = np.ones(len(A)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    ca, cb = w @ A, w @ B
    H = ((A - ca) * w[:, None]).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return make_T(R, cb - R @ ca)


def fit_anchor(P, L, weights=None) -> np.ndarray:
    """Point ``a`` with ``|P_k - a| ≈ L_k`` (linearised sphere fit), shape (3,) [m].

    Uses ``|p|^2 - L^2 = 2 p·a - |a|^2``, linear in ``(a, |a|^2)``.
    """
    P = np.asarray(P, dtype=np.float64)
    L = np.asarray(L, dtype=np.float64)
    A = np.column_stack([2.0 * P, -np.ones(len(P))])
    b = np.sum(P**2, axis=1) - L**2
    if weights is not None:
        w = np.sqrt(np.asarray(weights, dtype=np.float64))
        A, b = A * w[:, None], b * w
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    return x[:3]
