"""The search box of the global solvers.

The default box is the paper's (rlsga, section 3.1): every length within
``+-8 mm`` and every angle within ``+-8 deg`` of the starting model. The
starting model is the nominal table with the measurement frame (tracker /
base transform) or the draw-wire anchor registered in closed form
(:func:`trainer.identify.prepare_problem`), so frame and anchor parameters
get their box around that registration; ``frame_mm`` / ``frame_deg`` set
their half-widths apart from the kinematic table's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.errors import InputError

__all__ = ["Bounds", "default_bounds"]


@dataclass(frozen=True, eq=False)
class Bounds:
    """A box ``lower <= x <= upper`` over the free parameters (m, rad).

    Attributes
    ----------
    lower, upper : ndarray, shape (n_free,)
    names : tuple of str
        Parameter names, for messages.
    """

    lower: np.ndarray
    upper: np.ndarray
    names: tuple = ()

    def __post_init__(self):
        lo = np.array(self.lower, dtype=np.float64)
        hi = np.array(self.upper, dtype=np.float64)
        if lo.shape != hi.shape or lo.ndim != 1:
            raise ValueError(f"lower and upper must be 1-D of one shape, got {lo.shape} and {hi.shape}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("bounds must be finite")
        if np.any(hi <= lo):
            bad = [self.names[i] if i < len(self.names) else str(i) for i in np.flatnonzero(hi <= lo)]
            raise ValueError(f"upper bound must exceed lower bound for: {', '.join(bad)}")
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "names", tuple(self.names))

    @property
    def n(self) -> int:
        return int(self.lower.size)

    @property
    def width(self) -> np.ndarray:
        return self.upper - self.lower

    def contains(self, x, *, atol: float = 0.0) -> np.ndarray:
        """True where ``x`` (shape (..., n)) lies in the box (within ``atol``)."""
        x = np.asarray(x, dtype=np.float64)
        return np.all((x >= self.lower - atol) & (x <= self.upper + atol), axis=-1)

    def clip(self, x) -> np.ndarray:
        return np.clip(np.asarray(x, dtype=np.float64), self.lower, self.upper)

    def to_unit(self, x) -> np.ndarray:
        """Map parameters to the unit cube ``[0, 1]^n`` (the solvers search there)."""
        return (np.asarray(x, dtype=np.float64) - self.lower) / self.width

    def from_unit(self, u) -> np.ndarray:
        """Inverse of :meth:`to_unit`; ``u`` in ``[0, 1]`` never leaves the box (no rounding past a wall)."""
        return np.clip(self.lower + np.asarray(u, dtype=np.float64) * self.width, self.lower, self.upper)


def _is_frame(name: str) -> bool:
    return name.startswith(("base_", "anchor_"))


def default_bounds(
    problem,
    *,
    bounds_mm: float = 8.0,
    bounds_deg: float = 8.0,
    frame_mm: float | None = None,
    frame_deg: float | None = None,
    center=None,
) -> Bounds:
    """The box ``center +- bounds`` over the free parameters of ``problem``.

    Parameters
    ----------
    problem : IdentificationProblem
        Its ``free`` names and ``units()`` decide which half-width applies.
    bounds_mm, bounds_deg : float
        Half-widths for lengths [mm] and angles [deg] of the kinematic
        table and the tool (default 8 and 8: the paper's).
    frame_mm, frame_deg : float, optional
        Half-widths for the base / tracker frame and the anchor, around
        their closed-form registration (default: ``bounds_mm`` / ``bounds_deg``).
    center : ndarray, shape (n_free,), optional
        Centre of the box (default ``problem.x0``, the starting model).

    Raises
    ------
    InputError
        For a half-width that is not a positive finite number.
    """
    for label, v in (("--bounds-mm", bounds_mm), ("--bounds-deg", bounds_deg), ("frame_mm", frame_mm), ("frame_deg", frame_deg)):
        if v is not None and not (np.isfinite(v) and v > 0):
            raise InputError(f"{label} must be a positive number, got {v!r}")
    frame_mm = bounds_mm if frame_mm is None else frame_mm
    frame_deg = bounds_deg if frame_deg is None else frame_deg
    c = problem.x0 if center is None else np.asarray(center, dtype=np.float64)
    half = np.empty(problem.n_free)
    for i, (name, unit) in enumerate(zip(problem.free, problem.units())):
        if unit == "deg":
            half[i] = np.deg2rad(frame_deg if _is_frame(name) else bounds_deg)
        else:
            half[i] = 1e-3 * (frame_mm if _is_frame(name) else bounds_mm)
    return Bounds(c - half, c + half, tuple(problem.free))
