"""Tracker exports (measurement CSV files) per CONTRACT: reading and writing.

One measured configuration per row. The measured columns decide the kind
(point, pose, smr3, distance). Everything is converted to SI at the edge:
joints rad, lengths m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["Measurements", "KINDS", "DataFormatError"]

KINDS = ("point", "pose", "smr3", "distance")


class DataFormatError(InputError):
    """A measurement file that cannot be read; names file, line and column."""


@dataclass(frozen=True, eq=False)
class Measurements:
    """Measured configurations, SI units.

    Attributes
    ----------
    kind : {"point", "pose", "smr3", "distance"}
    q : ndarray, shape (n, dof)
        Joint angles [rad].
    p : ndarray, shape (n, 3) or None
        point: measured position [m]; pose / smr3: position of the measured
        frame's origin [m] (for smr3, the frame built from the three SMRs).
    R : ndarray, shape (n, 3, 3) or None
        pose / smr3: orientation of the measured frame.
    L : ndarray, shape (n,) or None
        distance: draw-wire length [m].
    smr : ndarray, shape (n, 3, 3) or None
        smr3 only: the raw SMR positions, ``smr[k, j]`` is SMR ``j+1`` [m].
    sigma : ndarray, shape (n,)
        Measurement standard deviation [m] (``sigma_mm`` column, or the
        default when the file has none).
    temp_c, t_s : ndarray, shape (n,) or None
        Optional temperature [deg C] and time stamp [s].
    ids : tuple of str or None
        Optional ``id`` column.
    lines : ndarray of int, shape (n,)
        1-based line number of each row in the source file, for messages.
    source : str
        File the data came from.
    """

    kind: str
    q: np.ndarray
    p: np.ndarray | None = None
    R: np.ndarray | None = None
    L: np.ndarray | None = None
    smr: np.ndarray | None = None
    sigma: np.ndarray | None = None
    temp_c: np.ndarray | None = None
    t_s: np.ndarray | None = None
    ids: tuple | None = None
    lines: np.ndarray | None = None
    source: str = ""

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")
        n = self.q.shape[0]
        if self.sigma is None:
            object.__setattr__(self, "sigma", np.full(n, DEFAULT_SIGMA_M))
        if self.lines is None:
            object.__setattr__(self, "lines", np.arange(2, n + 2))

    def __len__(self) -> int:
        return int(self.q.shape[0])

    @property
    def dof(self) -> int:
        return int(self.q.shape[1])

    def subset(self, idx) -> "Measurements":
        """Rows ``idx`` (index array or boolean mask) as new Measurements."""
        idx = np.asarray(idx)

        def take(a):
            return None if a is None else a[idx]

        ids = None if self.ids is None else tuple(np.asarray(self.ids, dtype=object)[idx])
        return Measurements(
            kind=self.kind,
            q=self.q[idx],
            p=take(self.p),
            R=take(self.R),
            L=take(self.L),
            smr=take(self.smr),
            sigma=take(self.sigma),
            temp_c=take(self.temp_c),
            t_s=take(self.t_s),
            ids=ids,
            lines=take(self.lines),
            source=self.source,
        )


DEFAULT_SIGMA_M = 20e-6
"""Measurement std assumed when a file has no ``sigma_mm`` column [m]."""
