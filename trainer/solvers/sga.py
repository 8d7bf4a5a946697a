"""The snow geese algorithm (SGA; Tian et al. 2024, as used in the rlsga paper, section 3.1).

Three phases, in the unit cube of the box:

1. **Initialisation** ``X = lb + rand (ub - lb)`` (stratified: a Latin
   hypercube; the starting model is the first goose).
2. **Exploration** (flight angle ``phi < pi``, the herringbone / V formation):
   velocity update ``v <- c v + a`` with ``c = (4 t / T) exp(-4 t / T)`` and
   the acceleration ``a = k ((x_b - x) - 1.29 v^2 sin(phi))`` (1.29 is the
   air density of the drag term; ``k`` = ``acc_scale`` = 0.01 as in the
   authors' code), then the position update by rank: the leading 20 %
   ``x + b (x_b - x) + v``, the middle 60 % ``x + b (x_b - x) + e (x_c - x)
   - d (x_w - x) + v``, the last 20 % ``x + b (x_b - x) + e (x_c - x) + v``,
   with ``b ~ U(-2, 2)``, ``e ~ U(-1.5, 1.5)``, ``d ~ U(-1, 1)`` per goose,
   ``x_b`` the best goose so far, ``x_w`` the worst of the flock and ``x_c``
   its centre.
3. **Exploitation** (``phi >= pi``, straight-line flight): with ``g ~ U(0, 1)``
   per goose, ``x + (x - x_b) g`` when ``g > 0.5``, else
   ``x_b + (x - x_b) g B`` with ``B`` a d-dimensional Brownian step
   (standard normal per coordinate).

``phi ~ U(0, 2 pi)`` is drawn once per iteration, as in the original, so a
generation either explores or exploits. The flock moves without greedy
selection (the original's), the best goose is remembered; positions are
clipped to the box.

Choices the papers leave open, taken here: the centre ``x_c`` is the plain
mean of the flock ("the global center position of the population", rlsga
paper 3.2); ``B`` is one standard-normal draw per coordinate (a Brownian
displacement over unit time), not a cumulative sum over coordinates.
"""

from __future__ import annotations

import math

import numpy as np

from .base import PopulationSolver

__all__ = ["SGASolver"]


class SGASolver(PopulationSolver):
    """Snow geese algorithm.

    Parameters
    ----------
    population : int
        Geese M (paper 100).
    acc_scale : float
        ``k`` of the acceleration term.
    drag : float
        The drag coefficient of the acceleration (1.29).
    elite : float
        Fraction of leading (and of trailing) geese in the exploration update.
    """

    name = "sga"

    def __init__(self, population: int = 100, acc_scale: float = 1e-2, drag: float = 1.29, elite: float = 0.2):
        super().__init__(population)
        self.acc_scale = acc_scale
        self.drag = drag
        self.elite = elite

    # -- the pieces RLSGA reuses -------------------------------------------------
    def sga_velocity(self, t: int, T: int, X, V, xb, phi: float) -> np.ndarray:
        """SGA's velocity update ``c v + a`` (exploration phase), shape (M, n)."""
        c = (4.0 * t / T) * math.exp(-4.0 * t / T)
        return c * V + self.acc_scale * ((xb - X) - self.drag * V**2 * math.sin(phi))

    def sga_move(self, rng, X, V_new, f, xb, phi: float) -> np.ndarray:
        """SGA's position update (exploration or exploitation by ``phi``), clipped to the cube."""
        M, n = X.shape
        b = rng.uniform(-2.0, 2.0, (M, 1))
        e = rng.uniform(-1.5, 1.5, (M, 1))
        d = rng.uniform(-1.0, 1.0, (M, 1))
        g = rng.random((M, 1))
        B = rng.standard_normal((M, n))
        if phi < math.pi:
            order = np.argsort(f, kind="stable")
            rank = np.empty(M, dtype=int)
            rank[order] = np.arange(M)
            n_elite = max(1, int(round(self.elite * M)))
            lead = (rank < n_elite)[:, None]
            middle = ((rank >= n_elite) & (rank < M - n_elite))[:, None]
            xc = X.mean(axis=0)
            xw = X[order[-1]]
            Xn = X + b * (xb - X) + V_new
            Xn = Xn + np.where(lead, 0.0, e * (xc - X))
            Xn = Xn - np.where(middle, d * (xw - X), 0.0)
        else:
            Xn = np.where(g > 0.5, X + (X - xb) * g, xb + (X - xb) * g * B)
        return np.clip(Xn, 0.0, 1.0)

    def _search(self, obj, rng, n_iter, u0):
        M, n = self.population, u0.size
        X = self._initial(rng, n, u0)
        V = np.zeros((M, n))
        f = obj(X)
        obj.end_iteration()
        for t in range(1, n_iter):
            xb = obj.best_u
            phi = rng.uniform(0.0, 2.0 * math.pi)
            V = self.sga_velocity(t, n_iter, X, V, xb, phi)
            X = self.sga_move(rng, X, V, f, xb, phi)
            f = obj(X)
            obj.end_iteration()
        return None
