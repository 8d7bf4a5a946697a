"""The one interface every identification solver implements.

A solver minimises ``problem.cost(x)`` (half the sum of squared whitened
residuals, :class:`trainer.problem.IdentificationProblem`) and returns a
:class:`SolverResult`. Local solvers (LM) start from ``x0`` (default
``problem.x0``, the starting model); global solvers search a
:class:`~trainer.solvers.bounds.Bounds` box. Population solvers work in
the unit cube of the box (every parameter scaled to ``[0, 1]``), so one
set of coefficients serves millimetres and degrees alike, and evaluate a
whole population with one vectorised ``problem.batch_cost`` call.

Randomness comes only from the ``rng`` argument (a
``numpy.random.Generator``): the same seed gives the same result.
``budget`` is the number of cost evaluations a solver may spend.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from runtime.errors import InputError

from .bounds import Bounds

__all__ = ["Solver", "SolverResult", "PopulationSolver", "Progress"]

Progress = Callable[[int, float], None]
"""``progress(nfev, best_cost)``, called after every iteration."""


@dataclass(frozen=True, eq=False)
class SolverResult:
    """What a solver found.

    Attributes
    ----------
    x : ndarray, shape (n_free,)
        Best parameters (m, rad).
    cost : float
        ``problem.cost(x)``.
    history : ndarray, shape (nit,)
        Best cost after each iteration (LM: after each evaluation).
    nfev : int
        Cost (residual) evaluations spent.
    wall_s : float
        Wall-clock time [s].
    nit : int
    success : bool
    message : str
    info : dict
        Solver-specific extras (e.g. the policy network's training loss).
    """

    x: np.ndarray
    cost: float
    history: np.ndarray
    nfev: int
    wall_s: float
    nit: int = 0
    success: bool = True
    message: str = ""
    info: dict = field(default_factory=dict)


class Solver(ABC):
    """A minimiser of an identification problem's cost.

    ``__init__`` only stores options (sklearn style); :meth:`solve` does the work.
    """

    name: str = ""
    is_global: bool = False
    default_budget: int | None = None

    @abstractmethod
    def solve(
        self,
        problem,
        bounds: Bounds | None = None,
        *,
        rng: np.random.Generator | None = None,
        budget: int | None = None,
        progress: Progress | None = None,
        x0=None,
    ) -> SolverResult:
        """Minimise ``problem.cost``.

        Parameters
        ----------
        problem : IdentificationProblem
        bounds : Bounds, optional
            Search box (required by global solvers).
        rng : numpy.random.Generator, optional
            The only source of randomness (required by stochastic solvers).
        budget : int, optional
            Maximum number of cost evaluations (default: the solver's).
        progress : callable, optional
            ``progress(nfev, best_cost)`` after every iteration.
        x0 : ndarray, shape (n_free,), optional
            Starting point (default ``problem.x0``); population solvers put it
            into the initial population.
        """

    def __repr__(self) -> str:
        opts = ", ".join(f"{k}={v!r}" for k, v in vars(self).items())
        return f"{type(self).__name__}({opts})"


class _Objective:
    """Cost in unit-cube coordinates: counts evaluations, keeps the best, records history."""

    def __init__(self, problem, bounds: Bounds, progress: Progress | None):
        self.problem = problem
        self.bounds = bounds
        self.progress = progress
        self.nfev = 0
        self.best_u = None
        self.best_f = np.inf
        self.history: list[float] = []

    def __call__(self, U) -> np.ndarray:
        U = np.clip(np.atleast_2d(U), 0.0, 1.0)
        f = self.problem.batch_cost(self.bounds.from_unit(U))
        f = np.where(np.isfinite(f), f, np.inf)
        self.nfev += len(U)
        i = int(np.argmin(f))
        if f[i] < self.best_f:
            self.best_f, self.best_u = float(f[i]), U[i].copy()
        return f

    def end_iteration(self) -> None:
        self.history.append(self.best_f)
        if self.progress is not None:
            self.progress(self.nfev, self.best_f)


class PopulationSolver(Solver):
    """Base of the population (global) solvers: box, budget, unit cube, bookkeeping.

    Subclasses implement :meth:`_search`, which evaluates populations with
    ``obj(U)`` (``U`` of shape (k, n) in the unit cube) and calls
    ``obj.end_iteration()`` after each generation.
    """

    is_global = True
    default_budget = 6000  # the paper's M = 100 individuals x 60 iterations

    def __init__(self, population: int = 100):
        self.population = int(population)

    def solve(self, problem, bounds=None, *, rng=None, budget=None, progress=None, x0=None) -> SolverResult:
        if bounds is None:
            raise InputError(f"solver {self.name!r} is a global search and needs bounds")
        if rng is None:
            raise InputError(f"solver {self.name!r} is stochastic and needs an rng (a seed)")
        if bounds.n != problem.n_free:
            raise ValueError(f"bounds have {bounds.n} parameters but the problem has {problem.n_free}")
        if self.population < 4:
            raise InputError(f"population must be at least 4, got {self.population}")
        budget = self.default_budget if budget is None else int(budget)
        n_iter = budget // self.population
        if n_iter < 2:
            raise InputError(
                f"budget {budget} is too small for solver {self.name!r}: it needs at least "
                f"2 x population = {2 * self.population} cost evaluations"
            )
        x0 = problem.x0 if x0 is None else np.asarray(x0, dtype=np.float64)
        u0 = np.clip(bounds.to_unit(x0), 0.0, 1.0)
        obj = _Objective(problem, bounds, progress)
        t0 = time.perf_counter()
        info = self._search(obj, rng, n_iter, u0) or {}
        wall = time.perf_counter() - t0
        x = bounds.from_unit(obj.best_u)
        return SolverResult(
            x=x,
            cost=float(obj.best_f),
            history=np.asarray(obj.history),
            nfev=obj.nfev,
            wall_s=wall,
            nit=len(obj.history),
            success=True,
            message=f"{self.name}: budget of {obj.nfev} cost evaluations used ({len(obj.history)} generations)",
            info=info,
        )

    def _initial(self, rng: np.random.Generator, n: int, u0) -> np.ndarray:
        """Latin-hypercube sample of the unit cube (``X = lb + rand (ub - lb)``, stratified), start first."""
        M = self.population
        U = (rng.permuted(np.tile(np.arange(M), (n, 1)), axis=1).T + rng.random((M, n))) / M
        U[0] = u0
        return U

    @abstractmethod
    def _search(self, obj: _Objective, rng: np.random.Generator, n_iter: int, u0: np.ndarray) -> dict | None:
        """Run ``n_iter`` generations (the first is the initial population)."""
