"""Levenberg–Marquardt: scipy's ``least_squares`` on the whitened residuals.

Without bounds this is MINPACK's LM (``method="lm"``), exactly what
``edgecomp identify --solver lm`` has always run; with bounds (or a robust
loss) it is the trust-region-reflective method (``method="trf"``), which
keeps every iterate inside the box.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares

from .base import Solver, SolverResult

__all__ = ["LMSolver"]


class LMSolver(Solver):
    """Local least squares with the analytic Jacobian.

    Parameters
    ----------
    loss : {"linear", "soft_l1", "huber", "cauchy"}
        Residual loss (anything but ``linear`` needs ``trf``).
    f_scale : float
        Soft margin of a robust loss, in whitened residual units.
    tol : float
        ``xtol = ftol = gtol``.
    """

    name = "lm"
    is_global = False
    default_budget = None  # scipy's default: 100 * (n + 1) evaluations

    def __init__(self, loss: str = "linear", f_scale: float = 1.0, tol: float = 1e-12):
        self.loss = loss
        self.f_scale = f_scale
        self.tol = tol

    def solve(self, problem, bounds=None, *, rng=None, budget=None, progress=None, x0=None) -> SolverResult:
        x0 = problem.x0 if x0 is None else np.asarray(x0, dtype=np.float64)
        history: list[float] = []
        best = [np.inf]

        def fun(x):
            r = problem.residuals(x)
            c = 0.5 * float(r @ r)
            best[0] = min(best[0], c)
            history.append(best[0])
            if progress is not None:
                progress(len(history), best[0])
            return r

        kw = {}
        if bounds is not None:
            kw["bounds"] = (bounds.lower, bounds.upper)
            x0 = bounds.clip(x0)
        method = "lm" if (bounds is None and self.loss == "linear") else "trf"
        t0 = time.perf_counter()
        res = least_squares(
            fun,
            x0,
            jac=problem.jacobian,
            method=method,
            loss=self.loss,
            f_scale=self.f_scale,
            x_scale="jac",
            max_nfev=budget,
            xtol=self.tol,
            ftol=self.tol,
            gtol=self.tol,
            **kw,
        )
        wall = time.perf_counter() - t0
        return SolverResult(
            x=res.x,
            cost=problem.cost(res.x),
            history=np.asarray(history),
            nfev=int(res.nfev),
            wall_s=wall,
            nit=int(res.nfev),
            success=bool(res.success),
            message=str(res.message),
            info={"method": method, "njev": None if res.njev is None else int(res.njev)},
        )
