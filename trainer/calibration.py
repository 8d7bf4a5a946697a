"""The result of geometric identification and its file, ``CAL.json``.

``CAL.json`` (format 1) is plain JSON in file units (mm, degrees)::

    {
      "format": 1, "kind": "edgecomp.calibration", "created": "2026-12-12T15:30:00Z",
      "robot": "kuka-kr300-r2500", "robot_sha256": "…",   # of the NOMINAL robot file
      "frame": "base" | "tracker",
      "calibrated_robot": { … same schema as models/robots/*.toml … },
      "T_tracker_base": {"xyz_mm": […], "rpy_deg": […]} | null,   # frame = tracker
      "anchor_mm": [x, y, z] | null,                               # distance data
      "baseline": {"T_world_base": {…}, "anchor_mm": …},           # nominal + fitted frame only
      "parameters": [{"name", "unit", "nominal", "value", "delta", "std", "status", "reason"}, …],
      "identifiability": {"condition_number": …, "n_free": …, "dropped": [{"name", "reason", "detail"}]},
      "fit": {"n", "kind", "loss", "sigma_scale", "nominal": {…}, "geometric": {…}, …},
      "outliers": [{"line", "id", "error_mm", "z"}],
      "holdout": {"nominal": {…}, "geometric": {…}} (when --holdout was given)
    }

``status`` is ``identified`` (``std`` is its standard deviation, from the
residual spread and the Jacobian at the solution) or ``fixed`` with a
``reason``: not measurable by this kind of data, redundant with named
parameters, unobservable, or fixed by the user.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from runtime.errors import InputError
from runtime.fileio import atomic_write_text
from runtime.robot import RobotModel, robot_from_dict, robot_to_dict
from runtime.transforms import T_to_xyz_rpy, xyz_rpy_to_T

__all__ = ["Calibration", "ParameterEstimate", "error_stats", "load_calibration", "FORMAT"]

FORMAT = 1


def error_stats(err_m) -> dict:
    """``{"n", "mean_mm", "rms_mm", "max_mm"}`` of errors given in metres."""
    e = np.asarray(err_m, dtype=np.float64) * 1e3
    if e.size == 0:
        return {"n": 0, "mean_mm": float("nan"), "rms_mm": float("nan"), "max_mm": float("nan")}
    return {
        "n": int(e.size),
        "mean_mm": float(e.mean()),
        "rms_mm": float(np.sqrt(np.mean(e**2))),
        "max_mm": float(e.max()),
    }


def _unit(name: str) -> str:
    tail = name.split("_")[-1]
    return "deg" if tail.startswith(("alpha", "theta")) or tail in ("rx", "ry", "rz") else "mm"


def _to_file(name: str, v: float) -> float:
    return math.degrees(v) if _unit(name) == "deg" else v * 1e3


def _from_file(name: str, v: float) -> float:
    return math.radians(v) if _unit(name) == "deg" else v * 1e-3


@dataclass(frozen=True)
class ParameterEstimate:
    """One parameter, SI units (m, rad)."""

    name: str
    nominal: float
    value: float
    std: float
    status: str  # "identified" | "fixed"
    reason: str = ""

    def to_json(self) -> dict:
        n = self.name
        return {
            "name": n,
            "unit": _unit(n),
            "nominal": _to_file(n, self.nominal),
            "value": _to_file(n, self.value),
            "delta": _to_file(n, self.value - self.nominal),
            "std": _to_file(n, self.std),
            "status": self.status,
            "reason": self.reason,
        }

    @classmethod
    def from_json(cls, d: dict) -> "ParameterEstimate":
        n = d["name"]
        return cls(n, _from_file(n, d["nominal"]), _from_file(n, d["value"]), _from_file(n, d["std"]), d["status"], d.get("reason", ""))


def _frame_json(T):
    if T is None:
        return None
    xyz, rpy = T_to_xyz_rpy(T)
    return {"xyz_mm": (xyz * 1e3).tolist(), "rpy_deg": np.rad2deg(rpy).tolist()}


def _frame_from_json(d):
    if d is None:
        return None
    return xyz_rpy_to_T(np.asarray(d["xyz_mm"]) * 1e-3, np.deg2rad(d["rpy_deg"]))


@dataclass(frozen=True, eq=False)
class Calibration:
    """Identified geometry.

    Attributes
    ----------
    nominal : RobotModel
    robot : RobotModel
        Calibrated robot in its own base frame (tool included).
    frame : {"base", "tracker"}
    T_tracker_base : ndarray (4, 4) or None
        Identified tracker transform (``frame="tracker"``).
    anchor : ndarray (3,) or None
        Anchor of distance data, base frame [m].
    """

    nominal: RobotModel
    robot: RobotModel
    frame: str
    T_tracker_base: np.ndarray | None
    anchor: np.ndarray | None
    parameters: list
    condition_number: float
    dropped: list
    fit: dict
    outliers: list = field(default_factory=list)
    rot_sigma_rad: float | None = None
    baseline_T_world_base: np.ndarray | None = None
    baseline_anchor: np.ndarray | None = None
    holdout: dict | None = None
    created: str = ""

    def world_model(self) -> RobotModel:
        """The calibrated robot expressed in the measurement frame of the data."""
        if self.T_tracker_base is not None:
            return replace(self.robot, T_world_base=self.T_tracker_base)
        return self.robot

    def baseline_model(self) -> RobotModel:
        """Nominal kinematics with only the measurement frame fitted (the 'nominal' stage)."""
        if self.baseline_T_world_base is None:
            return self.nominal
        return replace(self.nominal, T_world_base=self.baseline_T_world_base)

    def identified(self) -> list:
        return [p for p in self.parameters if p.status == "identified"]

    def with_holdout(self, stats: dict) -> "Calibration":
        return replace(self, holdout=stats)

    # -- file -------------------------------------------------------------------
    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "kind": "edgecomp.calibration",
            "created": self.created or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "robot": self.nominal.name,
            "robot_sha256": self.nominal.sha256(),
            "nominal_robot": robot_to_dict(self.nominal),
            "frame": self.frame,
            "calibrated_robot": robot_to_dict(self.robot),
            "T_tracker_base": _frame_json(self.T_tracker_base),
            "anchor_mm": None if self.anchor is None else (np.asarray(self.anchor) * 1e3).tolist(),
            "baseline": {
                "T_world_base": _frame_json(self.baseline_T_world_base),
                "anchor_mm": None if self.baseline_anchor is None else (np.asarray(self.baseline_anchor) * 1e3).tolist(),
            },
            "parameters": [p.to_json() for p in self.parameters],
            "identifiability": {
                "condition_number": self.condition_number,
                "n_free": len(self.identified()),
                "dropped": self.dropped,
            },
            "rot_sigma_deg": None if self.rot_sigma_rad is None else math.degrees(self.rot_sigma_rad),
            "fit": self.fit,
            "outliers": self.outliers,
            "holdout": self.holdout,
        }

    def save(self, path, *, force: bool = False) -> Path:
        text = json.dumps(self.to_json(), indent=2, allow_nan=True) + "\n"
        return atomic_write_text(path, text, force=force)

    @classmethod
    def from_json(cls, d: dict, *, source: str = "<json>") -> "Calibration":
        if d.get("kind") != "edgecomp.calibration":
            raise InputError(f"{source}: not an edgecomp calibration file (kind={d.get('kind')!r})")
        if d.get("format") != FORMAT:
            raise InputError(f"{source}: calibration format {d.get('format')!r} is not supported (expected {FORMAT})")
        try:
            nominal = robot_from_dict(d["nominal_robot"], source=f"{source}: nominal_robot")
            robot = robot_from_dict(d["calibrated_robot"], source=f"{source}: calibrated_robot")
            return cls(
                nominal=nominal,
                robot=robot,
                frame=d["frame"],
                T_tracker_base=_frame_from_json(d.get("T_tracker_base")),
                anchor=None if d.get("anchor_mm") is None else np.asarray(d["anchor_mm"]) * 1e-3,
                parameters=[ParameterEstimate.from_json(p) for p in d["parameters"]],
                condition_number=d["identifiability"]["condition_number"],
                dropped=d["identifiability"]["dropped"],
                fit=d["fit"],
                outliers=d.get("outliers", []),
                rot_sigma_rad=None if d.get("rot_sigma_deg") is None else math.radians(d["rot_sigma_deg"]),
                baseline_T_world_base=_frame_from_json(d.get("baseline", {}).get("T_world_base")),
                baseline_anchor=None
                if d.get("baseline", {}).get("anchor_mm") is None
                else np.asarray(d["baseline"]["anchor_mm"]) * 1e-3,
                holdout=d.get("holdout"),
                created=d.get("created", ""),
            )
        except (KeyError, TypeError) as e:
            raise InputError(f"{source}: malformed calibration file: missing or bad {e}") from None


def load_calibration(path) -> Calibration:
    """Read ``CAL.json``; a bad file raises :class:`InputError` naming it."""
    path = Path(path)
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path}:{e.lineno}: invalid JSON: {e.msg}") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read: {e.strerror}") from None
    return Calibration.from_json(d, source=str(path))
