"""Robot model files (``models/robots/<name>.toml``) and the kinematic model.

A :class:`RobotModel` is a frozen value object: DH or modified-DH table,
joint signs and limits, the tool (measured point / TCP in the flange frame)
and the base (robot base in the measurement frame, identity by default).
Internally everything is metres and radians; the file is mm and degrees.

Identification works on a flat parameter vector, see :func:`param_names`:
for each joint ``alpha, a, theta, d`` (theta is the joint's angle offset),
then the base ``x, y, z, rx, ry, rz`` and the tool ``x, y, z, rx, ry, rz``
(translations in m, angles in rad, Euler angles intrinsic XYZ).
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .errors import InputError
from .transforms import T_to_xyz_rpy, xyz_rpy_to_T

__all__ = [
    "RobotModel",
    "RobotFileError",
    "load_robot",
    "robot_from_dict",
    "robot_to_dict",
    "builtin_robot_dir",
    "resolve_robot_path",
    "param_names",
    "JOINT_PARAMS",
    "FRAME_PARAMS",
]

JOINT_PARAMS = ("alpha", "a", "theta", "d")
FRAME_PARAMS = ("x", "y", "z", "rx", "ry", "rz")
_CONVENTIONS = ("dh", "mdh")


class RobotFileError(InputError):
    """A robot model file that cannot be used; the message names file and key."""


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class RobotModel:
    """Kinematic model of a serial robot (SI units).

    Attributes
    ----------
    name : str
    convention : {"dh", "mdh"}
        ``dh``: ``RotZ(theta) TransZ(d) TransX(a) RotX(alpha)`` per joint;
        ``mdh`` (Craig): ``RotX(alpha) TransX(a) RotZ(theta) TransZ(d)``.
    alpha, a, theta_offset, d : ndarray, shape (dof,)
        DH table [rad, m, rad, m].
    sign : ndarray, shape (dof,)
        ``theta = sign * q + theta_offset``.
    limits : ndarray, shape (dof, 2)
        Joint limits on ``q`` [rad].
    T_flange_tool : ndarray, shape (4, 4)
        Tool frame (the measured point for point data) in the flange frame.
    T_world_base : ndarray, shape (4, 4)
        Robot base in the measurement (world / tracker) frame.
    """

    name: str
    convention: str
    alpha: np.ndarray
    a: np.ndarray
    theta_offset: np.ndarray
    d: np.ndarray
    sign: np.ndarray
    limits: np.ndarray
    T_flange_tool: np.ndarray = field(default_factory=lambda: _ro(np.eye(4)))
    T_world_base: np.ndarray = field(default_factory=lambda: _ro(np.eye(4)))
    source: str = ""

    def __post_init__(self):
        for f in ("alpha", "a", "theta_offset", "d", "sign", "limits", "T_flange_tool", "T_world_base"):
            object.__setattr__(self, f, _ro(getattr(self, f)))
        if self.convention not in _CONVENTIONS:
            raise ValueError(f"convention must be one of {_CONVENTIONS}, got {self.convention!r}")
        n = self.alpha.shape[0]
        for f in ("a", "theta_offset", "d", "sign"):
            if getattr(self, f).shape != (n,):
                raise ValueError(f"{f} must have shape ({n},)")
        if self.limits.shape != (n, 2):
            raise ValueError(f"limits must have shape ({n}, 2)")

    @property
    def dof(self) -> int:
        return int(self.alpha.shape[0])

    @property
    def n_params(self) -> int:
        return 4 * self.dof + 12

    # -- flat parameter vector ------------------------------------------------
    def to_vector(self) -> np.ndarray:
        """Parameters as a flat vector, order of :func:`param_names`."""
        joints = np.stack([self.alpha, self.a, self.theta_offset, self.d], axis=1).ravel()
        bx, br = T_to_xyz_rpy(self.T_world_base)
        tx, tr = T_to_xyz_rpy(self.T_flange_tool)
        return np.concatenate([joints, bx, br, tx, tr])

    def with_vector(self, v) -> "RobotModel":
        """A copy with the parameters of vector ``v`` (order of :func:`param_names`)."""
        v = np.asarray(v, dtype=np.float64)
        if v.shape != (self.n_params,):
            raise ValueError(f"parameter vector must have shape ({self.n_params},), got {v.shape}")
        n = self.dof
        j = v[: 4 * n].reshape(n, 4)
        base = v[4 * n : 4 * n + 6]
        tool = v[4 * n + 6 :]
        return replace(
            self,
            alpha=j[:, 0],
            a=j[:, 1],
            theta_offset=j[:, 2],
            d=j[:, 3],
            T_world_base=xyz_rpy_to_T(base[:3], base[3:]),
            T_flange_tool=xyz_rpy_to_T(tool[:3], tool[3:]),
        )

    def param_names(self) -> list[str]:
        return param_names(self.dof)

    def sha256(self) -> str:
        """Hash of the nominal kinematic description (name, table, signs, limits, tool).

        Comments and formatting of the file do not change it; any number does.
        """
        d = robot_to_dict(self)
        blob = json.dumps(d, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()

    def within_limits(self, q, margin=0.0) -> np.ndarray:
        """Boolean mask, shape (n,), true where every joint of ``q`` lies within limits."""
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        return np.all((q >= self.limits[:, 0] + margin) & (q <= self.limits[:, 1] - margin), axis=-1)


def param_names(dof: int) -> list[str]:
    """Names of the flat parameter vector: ``alpha1, a1, theta1, d1, …, base_x, …, tool_rz``."""
    names = [f"{p}{i + 1}" for i in range(dof) for p in JOINT_PARAMS]
    names += [f"base_{p}" for p in FRAME_PARAMS]
    names += [f"tool_{p}" for p in FRAME_PARAMS]
    return names


def builtin_robot_dir() -> Path:
    """The robot library shipped with edgecomp (``models/robots``)."""
    return Path(__file__).resolve().parent.parent / "models" / "robots"


def resolve_robot_path(spec: str | Path) -> Path:
    """A path to a robot file, or the name of a built-in one (``kuka-kr300-r2500``)."""
    p = Path(spec)
    if p.exists():
        return p
    cand = builtin_robot_dir() / f"{spec}.toml"
    if cand.exists():
        return cand
    known = sorted(x.stem for x in builtin_robot_dir().glob("*.toml"))
    raise RobotFileError(f"{spec}: no such robot file, and not a built-in robot (built-in: {', '.join(known)})")


def load_robot(path: str | Path) -> RobotModel:
    """Read a robot model file (or a built-in robot by name).

    Raises
    ------
    RobotFileError
        With the file name and the offending key in the message.
    """
    path = resolve_robot_path(path)
    try:
        blob = path.read_bytes()
    except OSError as e:
        raise RobotFileError(f"{path}: cannot read: {e.strerror}") from None
    try:
        raw = blob.decode("utf-8")
    except UnicodeDecodeError as e:
        line = blob.count(b"\n", 0, e.start) + 1
        col = e.start - (blob.rfind(b"\n", 0, e.start) + 1) + 1
        raise RobotFileError(f"{path}: line {line}, column {col}: not UTF-8 text (byte {e.start})") from None
    try:
        data = tomllib.loads(raw)
    except tomllib.TOMLDecodeError as e:
        raise RobotFileError(f"{path}: invalid TOML: {e}") from None
    return robot_from_dict(data, source=str(path))


def _num(where: str, v, *, length=None) -> float | list[float]:
    if length is None:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise RobotFileError(f"{where}: expected a finite number, got {v!r}")
        return float(v)
    if not isinstance(v, list) or len(v) != length:
        raise RobotFileError(f"{where}: expected a list of {length} numbers, got {v!r}")
    return [_num(f"{where}[{i}]", x) for i, x in enumerate(v)]


def _frame(where: str, tbl) -> np.ndarray:
    if not isinstance(tbl, dict):
        raise RobotFileError(f"{where}: expected a table with xyz_mm and rpy_deg")
    unknown = set(tbl) - {"xyz_mm", "rpy_deg"}
    if unknown:
        raise RobotFileError(f"{where}: unknown key(s) {sorted(unknown)} (allowed: xyz_mm, rpy_deg)")
    xyz = np.array(_num(f"{where}.xyz_mm", tbl.get("xyz_mm", [0.0, 0.0, 0.0]), length=3)) * 1e-3
    rpy = np.deg2rad(_num(f"{where}.rpy_deg", tbl.get("rpy_deg", [0.0, 0.0, 0.0]), length=3))
    return xyz_rpy_to_T(xyz, rpy)


_JOINT_KEYS = {"alpha_deg", "a_mm", "d_mm", "theta_offset_deg", "sign", "limits_deg", "name"}


def robot_from_dict(data: dict, *, source: str = "<dict>") -> RobotModel:
    """Build a :class:`RobotModel` from the parsed TOML structure of a robot file."""
    w = source
    if not isinstance(data, dict):
        raise RobotFileError(f"{w}: expected a table of robot keys, got {type(data).__name__}")
    if not isinstance(data.get("name"), str) or not data["name"]:
        raise RobotFileError(f"{w}: 'name' must be a non-empty string")
    conv = data.get("convention")
    if conv not in _CONVENTIONS:
        raise RobotFileError(f"{w}: 'convention' must be \"dh\" or \"mdh\", got {conv!r}")
    joints = data.get("joints")
    if not isinstance(joints, list) or not joints:
        raise RobotFileError(f"{w}: needs at least one [[joints]] table")
    unknown_top = set(data) - {"name", "convention", "joints", "tool", "base", "description", "reference"}
    if unknown_top:
        raise RobotFileError(f"{w}: unknown key(s) {sorted(unknown_top)}")
    for k in ("description", "reference"):
        if k in data and not isinstance(data[k], str):
            raise RobotFileError(f"{w}: '{k}' must be a string, got {data[k]!r}")
    cols = {k: [] for k in ("alpha", "a", "d", "theta_offset", "sign", "limits")}
    for i, j in enumerate(joints, start=1):
        jw = f"{w}: joints[{i}]"
        if not isinstance(j, dict):
            raise RobotFileError(f"{jw}: expected a table")
        unknown = set(j) - _JOINT_KEYS
        if unknown:
            raise RobotFileError(f"{jw}: unknown key(s) {sorted(unknown)} (allowed: {sorted(_JOINT_KEYS)})")
        for k in ("alpha_deg", "a_mm", "d_mm", "limits_deg"):
            if k not in j:
                raise RobotFileError(f"{jw}: missing '{k}'")
        cols["alpha"].append(math.radians(_num(f"{jw}.alpha_deg", j["alpha_deg"])))
        cols["a"].append(_num(f"{jw}.a_mm", j["a_mm"]) * 1e-3)
        cols["d"].append(_num(f"{jw}.d_mm", j["d_mm"]) * 1e-3)
        cols["theta_offset"].append(math.radians(_num(f"{jw}.theta_offset_deg", j.get("theta_offset_deg", 0.0))))
        sign = j.get("sign", 1)
        if sign not in (1, -1) or isinstance(sign, bool):
            raise RobotFileError(f"{jw}.sign: must be 1 or -1, got {sign!r}")
        cols["sign"].append(float(sign))
        lo, hi = _num(f"{jw}.limits_deg", j["limits_deg"], length=2)
        if not lo < hi:
            raise RobotFileError(f"{jw}.limits_deg: lower limit {lo} must be below upper limit {hi}")
        cols["limits"].append([math.radians(lo), math.radians(hi)])
    tool = _frame(f"{w}: [tool]", data.get("tool", {}))
    base = _frame(f"{w}: [base]", data.get("base", {}))
    return RobotModel(
        name=data["name"],
        convention=conv,
        alpha=cols["alpha"],
        a=cols["a"],
        theta_offset=cols["theta_offset"],
        d=cols["d"],
        sign=cols["sign"],
        limits=cols["limits"],
        T_flange_tool=tool,
        T_world_base=base,
        source=source,
    )


def _r(x, nd=9):
    return float(round(float(x), nd))


def robot_to_dict(robot: RobotModel) -> dict:
    """The robot file structure (mm, degrees) of a model; inverse of :func:`robot_from_dict`."""
    joints = []
    for i in range(robot.dof):
        joints.append(
            {
                "alpha_deg": _r(math.degrees(robot.alpha[i])),
                "a_mm": _r(robot.a[i] * 1e3),
                "d_mm": _r(robot.d[i] * 1e3),
                "theta_offset_deg": _r(math.degrees(robot.theta_offset[i])),
                "sign": int(robot.sign[i]),
                "limits_deg": [_r(math.degrees(robot.limits[i, 0])), _r(math.degrees(robot.limits[i, 1]))],
            }
        )
    tx, tr = T_to_xyz_rpy(robot.T_flange_tool)
    bx, br = T_to_xyz_rpy(robot.T_world_base)
    return {
        "name": robot.name,
        "convention": robot.convention,
        "joints": joints,
        "tool": {"xyz_mm": [_r(v * 1e3) for v in tx], "rpy_deg": [_r(math.degrees(v)) for v in tr]},
        "base": {"xyz_mm": [_r(v * 1e3) for v in bx], "rpy_deg": [_r(math.degrees(v)) for v in br]},
    }
