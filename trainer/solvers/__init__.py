"""Solvers for the geometric identification problem, behind one interface.

``lm`` (Levenberg–Marquardt, local, the default) and the global searches of
the rlsga paper: ``de`` (differential evolution), ``pso`` (particle swarm),
``sga`` (snow geese algorithm) and ``rlsga`` (SGA guided by a policy network
trained on SGA's own behaviour). Each lives in its own module and is
imported only when used (a lazy name -> "module:Class" registry).

>>> solver = make_solver("sga", population=50)
>>> res = solver.solve(problem, default_bounds(problem), rng=np.random.default_rng(0), budget=3000)
"""

from __future__ import annotations

import importlib

from runtime.errors import InputError

from .base import PopulationSolver, Progress, Solver, SolverResult
from .bounds import Bounds, default_bounds

__all__ = [
    "SOLVERS",
    "GLOBAL_SOLVERS",
    "make_solver",
    "Solver",
    "SolverResult",
    "PopulationSolver",
    "Progress",
    "Bounds",
    "default_bounds",
]

SOLVERS = {
    "lm": "trainer.solvers.lm:LMSolver",
    "de": "trainer.solvers.de:DESolver",
    "pso": "trainer.solvers.pso:PSOSolver",
    "sga": "trainer.solvers.sga:SGASolver",
    "rlsga": "trainer.solvers.rlsga:RLSGASolver",
}
GLOBAL_SOLVERS = ("de", "pso", "sga", "rlsga")


def make_solver(name: str, **options) -> Solver:
    """The solver called ``name`` with its options (see each module)."""
    if name not in SOLVERS:
        raise InputError(f"unknown solver {name!r} (choose from {', '.join(SOLVERS)})")
    mod, cls = SOLVERS[name].split(":")
    return getattr(importlib.import_module(mod), cls)(**options)
