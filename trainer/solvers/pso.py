"""Particle swarm optimisation (the paper's M3), global-best topology, vectorised.

``v <- w v + c1 r1 (p_best - x) + c2 r2 (g_best - x)``, ``x <- x + v`` with
the paper's settings (M = 100, c1 = c2 = 1.2, w = 0.8; rlsga paper,
Table 3), in the unit cube of the box. Velocities are clamped to
``v_max`` (a fraction of the box per step); a particle that hits a wall
stops there (its velocity component is zeroed), so every evaluated point
lies inside the box.
"""

from __future__ import annotations

import numpy as np

from .base import PopulationSolver

__all__ = ["PSOSolver"]


class PSOSolver(PopulationSolver):
    """Particle swarm.

    Parameters
    ----------
    population : int
        Particles M (paper 100).
    inertia : float
        w (paper 0.8).
    c1, c2 : float
        Cognitive and social coefficients (paper 1.2, 1.2).
    v_max : float
        Velocity clamp, fraction of the box width per step.
    """

    name = "pso"

    def __init__(self, population: int = 100, inertia: float = 0.8, c1: float = 1.2, c2: float = 1.2, v_max: float = 0.2):
        super().__init__(population)
        self.inertia = inertia
        self.c1 = c1
        self.c2 = c2
        self.v_max = v_max

    def _search(self, obj, rng, n_iter, u0):
        M, n = self.population, u0.size
        X = self._initial(rng, n, u0)
        V = rng.uniform(-self.v_max, self.v_max, (M, n)) * 0.1
        f = obj(X)
        obj.end_iteration()
        P, fp = X.copy(), f.copy()
        for _ in range(1, n_iter):
            g = P[np.argmin(fp)]
            r1, r2 = rng.random((M, n)), rng.random((M, n))
            V = self.inertia * V + self.c1 * r1 * (P - X) + self.c2 * r2 * (g - X)
            V = np.clip(V, -self.v_max, self.v_max)
            X = X + V
            wall = (X < 0.0) | (X > 1.0)
            X = np.clip(X, 0.0, 1.0)
            V = np.where(wall, 0.0, V)
            f = obj(X)
            better = f < fp
            P[better], fp[better] = X[better], f[better]
            obj.end_iteration()
        return None
