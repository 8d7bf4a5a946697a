"""Differential evolution (the paper's M4): scipy's implementation, vectorised, seeded.

``best/1/bin`` with the paper's settings (M = 100, F = 0.5, CR = 0.1;
rlsga paper, Table 3). The search runs in the unit cube of the box; the
initial population is a Latin hypercube drawn from the solver's ``rng``
with the starting model as its first member; the whole population is
evaluated with one ``batch_cost`` call per generation (``vectorized``,
``updating="deferred"``). No polishing: ``--refine`` does that with LM.
"""

from __future__ import annotations

from scipy.optimize import differential_evolution

from .base import PopulationSolver

__all__ = ["DESolver"]


class DESolver(PopulationSolver):
    """Differential evolution.

    Parameters
    ----------
    population : int
        Individuals M (paper 100).
    mutation : float or (float, float)
        Differential weight F (paper 0.5; a tuple dithers).
    recombination : float
        Crossover probability CR (paper 0.1).
    strategy : str
        scipy strategy name.
    """

    name = "de"

    def __init__(self, population: int = 100, mutation=0.5, recombination: float = 0.1, strategy: str = "best1bin"):
        super().__init__(population)
        self.mutation = mutation
        self.recombination = recombination
        self.strategy = strategy

    def _search(self, obj, rng, n_iter, u0):
        n = u0.size
        init = self._initial(rng, n, u0)

        calls = [0]

        def callback(intermediate_result):
            obj.end_iteration()

        def func(U_cols):  # vectorized: shape (n, S)
            f = obj(U_cols.T)
            calls[0] += 1
            if calls[0] == 1:  # the initial generation: recorded like every other
                obj.end_iteration()
            return f

        res = differential_evolution(
            func,
            [(0.0, 1.0)] * n,
            strategy=self.strategy,
            maxiter=n_iter - 1,
            init=init,
            mutation=self.mutation,
            recombination=self.recombination,
            rng=rng,
            tol=0.0,
            atol=0.0,
            polish=False,
            updating="deferred",
            vectorized=True,
            callback=callback,
        )
        return {"scipy_nit": int(res.nit), "scipy_nfev": int(res.nfev)}
