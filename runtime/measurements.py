"""Tracker exports (measurement CSV files) per CONTRACT: reading and writing.

One measured configuration per row. The measured columns decide the kind
(point, pose, smr3, distance). Everything is converted to SI at the edge:
joints rad, lengths m.

File format (CONTRACT, "Tracker export")
----------------------------------------
- UTF-8 text (a leading BOM is tolerated), one header row, then one row per
  measured configuration. Lines whose first non-blank character is ``#`` are
  comments; blank lines are skipped. Line numbers in messages count every
  physical line of the file, comments and blank lines included.
- Fields are separated by ``sep`` (default ``,``) and use ``decimal`` (default
  ``.``) as the decimal mark; ``sep=";", decimal=","`` reads European
  spreadsheet exports. Thousand separators (``1.234,5``) are *not* supported:
  such a value is an error. A field may be quoted (``"a;b"``) but may not span
  lines. Surrounding blanks of every field are stripped.
- Joint columns ``q1..qN`` [deg]; measured columns, which decide the kind:
  point ``x,y,z`` [mm]; pose ``x,y,z,rx,ry,rz`` [mm, deg, intrinsic XYZ Euler,
  ``R = Rx(rx) Ry(ry) Rz(rz)``]; smr3 ``p1x,p1y,p1z,p2x,…,p3z`` [mm];
  distance ``L`` [mm]. Optional ``sigma_mm`` (> 0), ``temp_c`` [deg C],
  ``t_s`` [s], ``id`` (text). Column names are case-sensitive; any other
  column is ignored with a warning.
- A columns map (``--columns MAP.toml``) renames and rescales the columns of
  another export::

      q1 = {from = "shoulder_pan_joint", unit = "rad"}
      x = {from = "measurement_x", unit = "m"}
      id = "point_name"            # a plain string: rename only

  Units: ``mm``, ``m`` for length columns (x, y, z, p1x..p3z, L, sigma_mm),
  ``deg``, ``rad`` for angle columns (q*, rx, ry, rz); ``temp_c``, ``t_s``
  and ``id`` take no unit. A file column that is not a map source keeps its
  own name; a file column whose name is the *target* of a map entry is
  ignored (with a warning), so there is one source for every column.

Every problem is reported by one :class:`DataFormatError` naming the file,
the line and the column, e.g. ``data.csv:17: column 'q3': 'abc' is not a
number``; reading stops at the first. The order: encoding, then the header
(names, joint columns, kind, columns map), then the rows in file order (field
count, then each value), then checks between rows (duplicated rows, degenerate
SMR triples).
"""

from __future__ import annotations

import csv
import io
import math
import re
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .fileio import atomic_write_text
from .transforms import euler_xyz_to_matrix, rot_x, rot_y

__all__ = [
    "Measurements",
    "KINDS",
    "DataFormatError",
    "DataFormatWarning",
    "DEFAULT_SIGMA_M",
    "SMR3_TOL",
    "read_measurements",
    "write_measurements",
    "read_joints",
    "write_joints",
    "pose_from_smr3",
    "smr3_degenerate",
]

KINDS = ("point", "pose", "smr3", "distance")


class DataFormatError(InputError):
    """A measurement file that cannot be read; names file, line and column."""


class DataFormatWarning(UserWarning):
    """A column of a measurement file that is ignored (used when no ``warn`` is given)."""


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

SMR3_TOL = 1e-3
"""Degeneracy threshold of an SMR triple: ``2 * area / longest_edge**2``.

An equilateral triangle gives 0.87; below ``SMR3_TOL`` the three SMRs are
treated as collinear or coincident (for a tool 100 mm across: a triangle
less than 0.1 mm high), where the frame of eq. 6 is undefined or dominated
by measurement noise."""


# ---------------------------------------------------------------------------
# smr3: the frame of three SMRs (bpnn paper, eq. 6) -- pure math
# ---------------------------------------------------------------------------


def smr3_degenerate(p1, p2, p3, *, tol: float = SMR3_TOL) -> np.ndarray:
    """Which SMR triples are too close to collinear / coincident for eq. 6.

    Parameters
    ----------
    p1, p2, p3 : array_like, shape (..., 3)
        Positions of SMR 1, 2, 3 (any length unit).
    tol : float
        Threshold on ``|(P2 - P3) x (P1 - P2)| / e**2`` (twice the triangle's
        area over its longest edge ``e`` squared, scale-free).

    Returns
    -------
    ndarray of bool, shape (...,)
        True where the triple is degenerate (including all-coincident and
        non-finite triples).
    """
    p1, p2, p3 = (np.asarray(p, dtype=np.float64) for p in (p1, p2, p3))
    a = p2 - p3
    b = p1 - p2
    c = p1 - p3
    e2 = np.max(np.stack([np.sum(v * v, axis=-1) for v in (a, b, c)]), axis=0)
    area2 = np.linalg.norm(np.cross(a, b), axis=-1)
    with np.errstate(invalid="ignore"):
        ok = area2 > tol * e2
    return ~ok


def pose_from_smr3(p1, p2, p3, *, tol: float = SMR3_TOL) -> np.ndarray:
    """Frame of a measuring tool with three SMRs, bpnn paper eq. 6.

    Exactly eq. 6 of the motion-decomposition paper (TriMule calibration):

    .. math::

        T_C = \\begin{bmatrix} R_C & r_C \\\\ 0 & 1 \\end{bmatrix},\\quad
        R_C = [n_x\\; n_y\\; n_z],\\quad r_C = (P_1 + P_2 + P_3) / 3

        n_x = \\frac{P_2 - P_3}{\\lVert P_2 - P_3 \\rVert},\\quad
        n_z = \\frac{(P_2 - P_3) \\times (P_1 - P_2)}
                   {\\lVert (P_2 - P_3) \\times (P_1 - P_2) \\rVert},\\quad
        n_y = n_z \\times n_x

    so the origin C is the centroid of the three SMRs, x points from P3 to
    P2, z is normal to the triangle P1 P2 P3 and P1 lies on the +y side of
    the line P3 P2.

    Parameters
    ----------
    p1, p2, p3 : array_like, shape (..., 3)
        SMR centres in the measurement frame (the result's translation has
        the same unit).
    tol : float
        Degeneracy threshold, see :func:`smr3_degenerate`.

    Returns
    -------
    T : ndarray, shape (..., 4, 4)
        Homogeneous pose of the tool frame C in the measurement frame.

    Raises
    ------
    ValueError
        If any triple is degenerate (collinear or coincident SMRs); the
        message gives the (flat) row indices.
    """
    p1, p2, p3 = (np.asarray(p, dtype=np.float64) for p in (p1, p2, p3))
    shape = np.broadcast_shapes(p1.shape, p2.shape, p3.shape)
    if shape[-1:] != (3,):
        raise ValueError(f"SMR positions must have shape (..., 3), got {shape}")
    bad = np.atleast_1d(smr3_degenerate(p1, p2, p3, tol=tol)).ravel()
    if bad.any():
        idx = np.flatnonzero(bad)
        more = "" if idx.size <= 5 else f" and {idx.size - 5} more"
        raise ValueError(
            f"SMR triple(s) at index {', '.join(map(str, idx[:5]))}{more} are collinear or "
            "coincident: the frame of eq. 6 is undefined"
        )
    a = p2 - p3
    n_x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    z = np.cross(a, p1 - p2)
    n_z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    n_y = np.cross(n_z, n_x)
    T = np.zeros(shape[:-1] + (4, 4))
    T[..., :3, 0] = n_x
    T[..., :3, 1] = n_y
    T[..., :3, 2] = n_z
    T[..., :3, 3] = (p1 + p2 + p3) / 3.0
    T[..., 3, 3] = 1.0
    return T


def _euler_xyz_from_matrix(R) -> np.ndarray:
    """Intrinsic XYZ angles (..., 3) [rad] with ``Rx Ry Rz == R`` also near ry = +-90 deg.

    ``ry`` from ``atan2`` (accurate near the poles), ``rx`` from the third
    column, then ``rz`` from what is left, ``Rz = (Rx Ry)^T R``: at gimbal lock
    ``rx`` is arbitrary but ``rz`` absorbs it, so the angles still reproduce R.
    """
    R = np.asarray(R, dtype=np.float64)
    ry = np.arctan2(R[..., 0, 2], np.hypot(R[..., 0, 0], R[..., 0, 1]))
    rx = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    Rz = np.swapaxes(rot_x(rx) @ rot_y(ry), -1, -2) @ R
    rz = np.arctan2(Rz[..., 1, 0], Rz[..., 0, 0])
    return np.stack([rx, ry, rz], axis=-1)


# ---------------------------------------------------------------------------
# The one parser: file -> header fields + rows of text, columns map applied
# ---------------------------------------------------------------------------

_JOINT_RE = re.compile(r"q([1-9][0-9]*)\Z")
_NUMBER_RE = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z")
_NONFINITE = {s + w for s in ("", "+", "-") for w in ("nan", "inf", "infinity")}

_POINT = ("x", "y", "z")
_EULER = ("rx", "ry", "rz")
_SMR = tuple(f"p{i}{c}" for i in (1, 2, 3) for c in "xyz")
_DIST = ("L",)
_MEASURED = {"point": _POINT, "pose": _POINT + _EULER, "smr3": _SMR, "distance": _DIST}
_LENGTH_COLS = frozenset(_POINT + _SMR + _DIST + ("sigma_mm",))
_ANGLE_COLS = frozenset(_EULER)
_PLAIN_COLS = frozenset(("temp_c", "t_s"))
_UNITS = {"length": ("mm", "m"), "angle": ("deg", "rad")}


def _column_kind(name: str) -> str | None:
    """'length', 'angle', 'plain', 'text' for a column of the format, else None."""
    if name in _LENGTH_COLS:
        return "length"
    if name in _ANGLE_COLS or _JOINT_RE.match(name):
        return "angle"
    if name in _PLAIN_COLS:
        return "plain"
    if name == "id":
        return "text"
    return None


def _to_si(values: np.ndarray, kind: str, unit: str | None) -> np.ndarray:
    """File values of a column in ``unit`` (None: the format's mm / deg) to m / rad."""
    if kind == "length":
        return values if unit == "m" else values / 1000.0
    if kind == "angle":
        return values if unit == "rad" else np.deg2rad(values)
    return values


@dataclass(frozen=True)
class _Field:
    index: int  # position in a row
    src: str  # name in the file's header
    name: str | None  # column of the format it feeds; None: not used
    unit: str | None  # unit from the columns map; None: the format's default

    def label(self) -> str:
        if self.name is None or self.name == self.src:
            return repr(self.src)
        return f"{self.src!r} ({self.name})"


@dataclass
class _Table:
    source: str
    header_line: int
    fields: list  # of _Field, in file order
    rows: list  # of list[str], stripped field texts
    lines: list  # of int, the physical line of each row
    ignored: list  # of (field, reason) for columns the map shadows
    sep: str

    def by_name(self) -> dict:
        return {f.name: f for f in self.fields if f.name is not None}

    def error(self, line: int, msg: str) -> DataFormatError:
        return DataFormatError(f"{self.source}:{line}: {msg}")


def _check_format_options(sep: str, decimal: str) -> None:
    if not isinstance(sep, str) or len(sep) != 1 or sep in '"\r\n#.+-' or sep.isalnum():
        raise InputError(f"separator must be one character such as ',', ';' or a tab, got {sep!r}")
    if decimal not in (".", ","):
        raise InputError(f"decimal mark must be '.' or ',', got {decimal!r}")
    if sep == decimal:
        raise InputError(f"separator and decimal mark are both {sep!r}; use --sep ';' with --decimal ','")


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise DataFormatError(f"{path}: cannot read: {e.strerror or e}") from None
    if raw.startswith(b"\xef\xbb\xbf"):
        raw = raw[3:]
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        col = e.start - (raw.rfind(b"\n", 0, e.start) + 1) + 1
        hint = " (it looks like UTF-16)" if raw[:2] in (b"\xff\xfe", b"\xfe\xff") else ""
        raise DataFormatError(
            f"{path}:{line}: not UTF-8 text{hint}: byte 0x{raw[e.start]:02x} at byte {col} of the line; "
            "save the export as UTF-8"
        ) from None


def _split(line: str, sep: str, where: str) -> list[str]:
    if '"' in line:
        try:
            fields = next(csv.reader([line], delimiter=sep, quotechar='"', strict=True))
        except csv.Error as e:
            raise DataFormatError(f"{where}: bad quoting: {e}") from None
    else:
        fields = line.split(sep)
    return [f.strip() for f in fields]


def _load_map(columns) -> tuple[str, dict]:
    """The columns map as ``(label for messages, {column: (source, unit)})``."""
    if isinstance(columns, dict):
        label, data = "columns map", columns
    else:
        label = str(columns)
        try:
            raw = Path(columns).read_bytes().decode("utf-8")
        except UnicodeDecodeError as e:
            raise DataFormatError(f"{label}: not UTF-8 text (byte {e.start})") from None
        except OSError as e:
            raise DataFormatError(f"{label}: cannot read: {e.strerror or e}") from None
        try:
            data = tomllib.loads(raw)
        except tomllib.TOMLDecodeError as e:
            raise DataFormatError(f"{label}: invalid TOML: {e}") from None
    out = {}
    sources = {}
    for key, entry in data.items():
        where = f"{label}: key {key!r}"
        kind = _column_kind(key)
        if kind is None:
            raise DataFormatError(
                f"{where}: not a column of the tracker format (expected q1..qN, x, y, z, rx, ry, rz, "
                "p1x..p3z, L, sigma_mm, temp_c, t_s or id)"
            )
        if isinstance(entry, str):
            entry = {"from": entry}
        if not isinstance(entry, dict):
            raise DataFormatError(f'{where}: expected {{from = "COLUMN", unit = "UNIT"}} or "COLUMN", got {entry!r}')
        unknown = set(entry) - {"from", "unit"}
        if unknown:
            raise DataFormatError(f"{where}: unknown key(s) {sorted(unknown)} (allowed: from, unit)")
        src = entry.get("from", key)
        if not isinstance(src, str) or not src.strip():
            raise DataFormatError(f"{where}: 'from' must be a non-empty column name, got {src!r}")
        src = src.strip()
        unit = entry.get("unit")
        if unit is not None:
            allowed = _UNITS.get(kind, ())
            if not allowed:
                raise DataFormatError(f"{where}: {key} takes no unit (units apply to length and angle columns)")
            if unit not in allowed:
                what = "an angle" if kind == "angle" else "a length"
                raise DataFormatError(
                    f"{where}: unit {unit!r} does not fit {key}, which is {what} (units: {', '.join(allowed)})"
                )
        if src in sources:
            raise DataFormatError(f"{where}: column {src!r} is already the source of {sources[src]!r}")
        sources[src] = key
        out[key] = (src, unit)
    return label, out


def _load_table(path, *, sep: str, decimal: str, columns) -> _Table:
    """Read a file into header fields and rows of stripped text (no number parsing)."""
    _check_format_options(sep, decimal)
    path = Path(path)
    source = str(path)
    text = _read_text(path)
    header = None
    header_line = 0
    rows, lines = [], []
    for lineno, line in enumerate(text.split("\n"), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        where = f"{source}:{lineno}"
        fields = _split(line.rstrip("\r"), sep, where)
        if header is None:
            header, header_line = fields, lineno
            continue
        rows.append(fields)  # the number of fields is checked by _parse_numbers, in file order
        lines.append(lineno)
    if header is None:
        raise DataFormatError(f"{source}: empty file: no header row" + (" (only comments)" if text.strip() else ""))
    seen = {}
    for i, name in enumerate(header):
        if not name:
            raise DataFormatError(
                f"{source}:{header_line}: field {i + 1} of the header is empty (a stray separator {sep!r}?)"
            )
        if name in seen:
            raise DataFormatError(
                f"{source}:{header_line}: column {name!r} appears twice (fields {seen[name] + 1} and {i + 1})"
            )
        seen[name] = i
    if all(_NUMBER_RE.match(h.replace(",", ".") if decimal == "," else h) for h in header):
        raise DataFormatError(
            f"{source}:{header_line}: the first row looks like numbers, not a header: "
            "a header row with the column names (q1, ..., x, y, z, ...) is needed"
        )
    fields, ignored = [], []
    mapping = {}
    if columns is not None:
        label, cmap = _load_map(columns)
        for key, (src, unit) in cmap.items():
            if src not in seen:
                avail = ", ".join(header[:20]) + (", ..." if len(header) > 20 else "")
                raise DataFormatError(f"{label}: key {key!r}: column {src!r} is not in {source} (its columns: {avail})")
            mapping[src] = (key, unit)
    targets = {key: src for src, (key, _) in mapping.items()}
    for i, name in enumerate(header):
        if name in mapping:
            key, unit = mapping[name]
            fields.append(_Field(i, name, key, unit))
        elif name in targets:
            f = _Field(i, name, None, None)
            fields.append(f)
            ignored.append((f, f"the columns map takes {name!r} from {targets[name]!r}"))
        else:
            fields.append(_Field(i, name, name if _column_kind(name) else None, None))
    if not rows:
        raise DataFormatError(f"{source}:{header_line}: header only, no data rows")
    return _Table(source, header_line, fields, rows, lines, ignored, sep)


def _parse_numbers(table: _Table, fields: list, decimal: str, *, positive=()) -> np.ndarray:
    """Numbers of ``fields`` for every row, shape (n, len(fields)), in SI units.

    Row by row, so that the first bad line of the file is the one reported:
    its number of fields, then each value (finite; > 0 for the columns
    named in ``positive``). Must run before any other use of ``table.rows``.
    """
    out = np.empty((len(table.rows), len(fields)))
    idx = [f.index for f in fields]
    pos = {c for c, f in enumerate(fields) if f.name in positive}
    nf = len(table.fields)
    for r, (row, line) in enumerate(zip(table.rows, table.lines)):
        if len(row) != nf:
            hint = f"; is the separator {table.sep!r} right?" if 1 in (len(row), nf) else ""
            raise table.error(
                line, f"{len(row)} field(s), but the header (line {table.header_line}) has {nf}{hint}"
            )
        for c, i in enumerate(idx):
            s = row[i]
            t = s
            if decimal == "," and "." not in s:
                t = s.replace(",", ".")
            if _NUMBER_RE.match(t):
                v = float(t)
                if math.isfinite(v):
                    if c in pos and not v > 0:
                        raise table.error(line, f"column {fields[c].label()}: must be > 0, got {s!r}")
                    out[r, c] = v
                    continue
                problem = f"{s!r} is not a finite number (too large)"
            elif not s:
                problem = "empty value, a number is needed"
            elif t.lower() in _NONFINITE:
                problem = f"{s!r} is not a finite number"
            else:
                problem = f"{s!r} is not a number"
                if decimal == "." and "," in s and _NUMBER_RE.match(s.replace(",", ".")):
                    problem += " (the decimal mark is '.'; European exports need --decimal ',')"
                elif decimal == "," and "." in s:
                    problem += " (the decimal mark is ','; '.' and thousand separators are not supported)"
            raise table.error(line, f"column {fields[c].label()}: {problem}")
    for c, f in enumerate(fields):
        out[:, c] = _to_si(out[:, c], _column_kind(f.name), f.unit)
    return out


def _joint_fields(table: _Table, dof: int) -> list:
    """The fields of q1..q_dof, in joint order; checks that they match ``dof``."""
    if not isinstance(dof, (int, np.integer)) or isinstance(dof, bool) or dof < 1:
        raise ValueError(f"dof must be a positive integer, got {dof!r}")
    joints = {}
    for f in table.fields:
        m = _JOINT_RE.match(f.name) if f.name else None
        if m:
            joints[int(m.group(1))] = f
    where = f"{table.source}:{table.header_line}"
    if not joints:
        raise DataFormatError(f"{where}: no joint columns; expected q1..q{dof} [deg]")
    top = max(joints)
    missing = [f"q{i}" for i in range(1, top + 1) if i not in joints]
    if missing:
        have = ", ".join(f"q{i}" for i in sorted(joints))
        raise DataFormatError(f"{where}: has joint columns {have}: missing {', '.join(missing)}")
    if top != dof:
        raise DataFormatError(
            f"{where}: the file has joint columns q1..q{top} but the robot has {dof} joint{'s' if dof != 1 else ''}"
        )
    return [joints[i] for i in range(1, dof + 1)]


def _emit(warn, msg: str) -> None:
    if warn is None:
        warnings.warn(msg, DataFormatWarning, stacklevel=4)
    else:
        warn(msg)


def _warn_ignored(table: _Table, unused: list, warn, what: str) -> None:
    if unused:
        names = ", ".join(repr(f.src) for f in unused)
        _emit(
            warn,
            f"{table.source}:{table.header_line}: ignoring column{'s' if len(unused) > 1 else ''} {names}: "
            f"{what}; map {'them' if len(unused) > 1 else 'it'} with --columns MAP.toml if needed",
        )
    for f, reason in table.ignored:
        _emit(warn, f"{table.source}:{table.header_line}: ignoring column {f.src!r}: {reason}")


def _measured_kind(table: _Table) -> str:
    """Decide the kind from the measured columns present; errors name missing / extra ones."""
    names = set(table.by_name())
    where = f"{table.source}:{table.header_line}"
    groups = {
        "point/pose": [c for c in _POINT + _EULER if c in names],
        "smr3": [c for c in _SMR if c in names],
        "distance": [c for c in _DIST if c in names],
    }
    present = {g: cols for g, cols in groups.items() if cols}
    if not present:
        raise DataFormatError(
            f"{where}: no measured columns; expected x,y,z (point), x,y,z,rx,ry,rz (pose), "
            "p1x,p1y,p1z,p2x,p2y,p2z,p3x,p3y,p3z (smr3) or L (distance)"
        )
    if len(present) > 1:
        parts = [f"{', '.join(cols)} ({g})" for g, cols in present.items()]
        raise DataFormatError(
            f"{where}: columns {' and '.join(parts)} cannot be in one file: a file holds one kind of "
            "measurement; remove the extra columns"
        )
    (group, cols), = present.items()
    if group == "point/pose":
        kind = "pose" if any(c in names for c in _EULER) else "point"
    else:
        kind = group
    need = _MEASURED[kind]
    missing = [c for c in need if c not in names]
    if missing:
        raise DataFormatError(
            f"{where}: {kind} data needs columns {','.join(need)}; missing {', '.join(missing)}"
            + (f" (has {', '.join(cols)})" if cols else "")
        )
    return kind


# ---------------------------------------------------------------------------
# Public readers and writers
# ---------------------------------------------------------------------------


def read_measurements(
    path,
    *,
    dof: int,
    columns=None,
    sep: str = ",",
    decimal: str = ".",
    warn=None,
    default_sigma_m: float = DEFAULT_SIGMA_M,
) -> Measurements:
    """Read a tracker export (CONTRACT "Tracker export", see the module docstring).

    Parameters
    ----------
    path : str or Path
        The CSV file.
    dof : int
        Number of joints of the robot; the file must have exactly ``q1..q<dof>``.
    columns : str, Path, dict or None
        Columns map (MAP.toml, or the parsed table) renaming and rescaling
        columns of another export.
    sep, decimal : str
        Field separator and decimal mark (``";"`` and ``","`` for European
        exports; thousand separators are not supported).
    warn : callable or None
        Called with a message for every ignored column; ``None`` issues a
        :class:`DataFormatWarning`.
    default_sigma_m : float
        Measurement std [m] when the file has no ``sigma_mm`` column.

    Returns
    -------
    Measurements
        SI units: ``q`` (n, dof) [rad]; point: ``p`` (n, 3) [m]; pose: ``p``,
        ``R`` (n, 3, 3) from intrinsic XYZ Euler angles; smr3: ``smr``
        (n, 3, 3) [m] and the frame of :func:`pose_from_smr3` in ``p``, ``R``;
        distance: ``L`` (n,) [m]. ``lines`` holds each row's line number.

    Raises
    ------
    DataFormatError
        The first problem of the file, naming file, line and column: a value
        that is not a finite number, ``sigma_mm <= 0``, a wrong number of
        fields, duplicated column names, joint columns that do not match
        ``dof``, a missing / ambiguous set of measured columns, a duplicated
        row (same joints and measurement), a degenerate SMR triple, an empty
        or header-only file, a file that is not UTF-8, a bad columns map.
    """
    if not (default_sigma_m > 0 and math.isfinite(default_sigma_m)):
        raise ValueError(f"default_sigma_m must be a positive number [m], got {default_sigma_m!r}")
    table = _load_table(path, sep=sep, decimal=decimal, columns=columns)
    jf = _joint_fields(table, dof)
    kind = _measured_kind(table)
    named = table.by_name()
    mf = [named[c] for c in _MEASURED[kind]]
    of = {c: named[c] for c in ("sigma_mm", "temp_c", "t_s") if c in named}
    used = {id(f) for f in jf + mf + list(of.values())} | ({id(named["id"])} if "id" in named else set())
    unused = [f for f in table.fields if id(f) not in used and not any(f is g for g, _ in table.ignored)]
    _warn_ignored(table, unused, warn, "not a column of the tracker format")

    vals = _parse_numbers(table, jf + mf + list(of.values()), decimal, positive=("sigma_mm",))
    nq, nm = len(jf), len(mf)
    q = vals[:, :nq]
    meas = vals[:, nq : nq + nm]
    opt = {c: vals[:, nq + nm + k] for k, c in enumerate(of)}
    lines = np.asarray(table.lines, dtype=np.int64)

    sigma = opt.get("sigma_mm")
    if sigma is None:
        sigma = np.full(len(lines), float(default_sigma_m))

    # The same joints and the same measurement twice: a copy-paste error.
    first = {}
    key = np.concatenate([q, meas], axis=1) + 0.0  # + 0.0 turns -0.0 into 0.0
    for r in range(key.shape[0]):
        k = key[r].tobytes()
        if k in first:
            raise table.error(
                lines[r], f"duplicate row: the same joints and measurement as line {lines[first[k]]}"
            )
        first[k] = r

    p = R = L = smr = None
    if kind == "point":
        p = meas.copy()
    elif kind == "pose":
        p = meas[:, :3].copy()
        R = euler_xyz_to_matrix(meas[:, 3:])
    elif kind == "smr3":
        smr = meas.reshape(-1, 3, 3).copy()
        bad = np.flatnonzero(smr3_degenerate(smr[:, 0], smr[:, 1], smr[:, 2]))
        if bad.size:
            raise table.error(
                lines[bad[0]],
                f"columns {', '.join(f.label() for f in mf)}: the three SMRs are collinear or coincident; "
                "the tool frame (bpnn paper eq. 6) is undefined",
            )
        T = pose_from_smr3(smr[:, 0], smr[:, 1], smr[:, 2])
        p = T[:, :3, 3].copy()
        R = T[:, :3, :3].copy()
    else:
        L = meas[:, 0].copy()
    ids = None
    if "id" in named:
        i = named["id"].index
        ids = tuple(row[i] for row in table.rows)
    return Measurements(
        kind=kind,
        q=q.copy(),
        p=p,
        R=R,
        L=L,
        smr=smr,
        sigma=np.array(sigma),
        temp_c=opt["temp_c"].copy() if "temp_c" in opt else None,
        t_s=opt["t_s"].copy() if "t_s" in opt else None,
        ids=ids,
        lines=lines,
        source=table.source,
    )


def read_joints(path, *, dof: int, columns=None, sep: str = ",", decimal: str = ".", warn=None):
    """Read a joint-only file (J.csv of ``edgecomp compensate`` / ``predict``).

    Same parser and rules as :func:`read_measurements` (and the same
    ``columns`` map, ``sep``, ``decimal``); only ``q1..q<dof>`` [deg] are
    required and read as numbers. Repeated rows are allowed (a program may
    visit a point twice).

    Returns
    -------
    q : ndarray, shape (n, dof)
        Joint angles [rad].
    extra : dict of str to list of str
        Every other column (by its name, after the columns map), as text, in
        file order, to pass through to an output. Each column other than
        ``id`` is reported by one warning through ``warn``.
    """
    table = _load_table(path, sep=sep, decimal=decimal, columns=columns)
    jf = _joint_fields(table, dof)
    skip = {id(f) for f in jf} | {id(f) for f, _ in table.ignored}
    others = [f for f in table.fields if id(f) not in skip]
    q = _parse_numbers(table, jf, decimal)
    extra = {}
    for f in others:
        extra[f.name or f.src] = [row[f.index] for row in table.rows]
    passed = [f for f in others if (f.name or f.src) != "id"]
    if passed:
        names = ", ".join(repr(f.src) for f in passed)
        _emit(
            warn,
            f"{table.source}:{table.header_line}: column{'s' if len(passed) > 1 else ''} {names}: "
            "not joint columns, passed through unchanged",
        )
    for f, reason in table.ignored:
        _emit(warn, f"{table.source}:{table.header_line}: ignoring column {f.src!r}: {reason}")
    return q, extra


def _check_text(name: str, s) -> str:
    if not isinstance(s, str):
        raise ValueError(f"{name}: values must be str, got {type(s).__name__}")
    if s != s.strip() or "\n" in s or "\r" in s:
        raise ValueError(f"{name}: {s!r} has surrounding blanks or a line break, which the reader would not keep")
    return s


def _csv_text(header: list, rows, comment) -> str:
    buf = io.StringIO()
    if comment:
        for line in str(comment).splitlines() or [""]:
            buf.write(f"# {line}".rstrip() + "\n")
    w = csv.writer(buf, delimiter=",", quotechar='"', lineterminator="\n", quoting=csv.QUOTE_MINIMAL)
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def _finite(name: str, a, shape) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite values")
    return a


def write_measurements(path, m: Measurements, *, force: bool = False, precision: int = 6, comment=None) -> Path:
    """Write measurements as the canonical tracker CSV, atomically.

    Columns ``q1..qN`` [deg], the kind's measured columns (point ``x,y,z``;
    pose ``x,y,z,rx,ry,rz``, intrinsic XYZ Euler angles [deg]; smr3 the raw
    SMR points ``p1x..p3z``; distance ``L``; lengths in mm), then
    ``sigma_mm`` (always), and ``temp_c``, ``t_s``, ``id`` when present.
    Numbers are fixed-point with ``precision`` decimals, except ``sigma_mm``
    which has ``precision`` significant digits (a small std never becomes 0).
    :func:`read_measurements` gives ``m`` back to that precision.

    Parameters
    ----------
    path : str or Path
    m : Measurements
    force : bool
        Overwrite an existing file.
    precision : int
        Decimals of the written numbers (mm, deg, deg C, s).
    comment : str or None
        Written first, each of its lines as a ``# `` comment line.

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    OutputExistsError
        ``path`` exists and not ``force``.
    ValueError
        ``m`` lacks the arrays of its kind, or holds non-finite values or
        ids the format cannot hold.
    """
    if not isinstance(precision, int) or precision < 0:
        raise ValueError(f"precision must be a non-negative integer, got {precision!r}")
    n, dof = m.q.shape
    q_deg = np.rad2deg(_finite("q", m.q, (n, dof)))
    header = [f"q{i}" for i in range(1, dof + 1)]
    cols = [q_deg]
    if m.kind == "point":
        header += list(_POINT)
        cols.append(_finite("p", m.p, (n, 3)) * 1000.0)
    elif m.kind == "pose":
        header += list(_POINT + _EULER)
        cols.append(_finite("p", m.p, (n, 3)) * 1000.0)
        cols.append(np.rad2deg(_euler_xyz_from_matrix(_finite("R", m.R, (n, 3, 3)))))
    elif m.kind == "smr3":
        header += list(_SMR)
        cols.append(_finite("smr", m.smr, (n, 3, 3)).reshape(n, 9) * 1000.0)
    else:
        header += list(_DIST)
        cols.append(_finite("L", m.L, (n,))[:, None] * 1000.0)
    fixed = np.concatenate(cols, axis=1)
    sigma_mm = _finite("sigma", m.sigma, (n,)) * 1000.0
    if not np.all(sigma_mm > 0):
        raise ValueError("sigma must be > 0")
    header.append("sigma_mm")
    tail = []
    if m.temp_c is not None:
        header.append("temp_c")
        tail.append(_finite("temp_c", m.temp_c, (n,)))
    if m.t_s is not None:
        header.append("t_s")
        tail.append(_finite("t_s", m.t_s, (n,)))
    ids = None
    if m.ids is not None:
        if len(m.ids) != n:
            raise ValueError(f"ids must have {n} entries, got {len(m.ids)}")
        ids = [_check_text("ids", s) for s in m.ids]
        header.append("id")
    rows = []
    for r in range(n):
        row = [f"{v:.{precision}f}" for v in fixed[r]]
        row.append(f"{sigma_mm[r]:.{max(precision, 1)}g}")
        row += [f"{t[r]:.{precision}f}" for t in tail]
        if ids is not None:
            row.append(ids[r])
        rows.append(row)
    return atomic_write_text(path, _csv_text(header, rows, comment), force=force)


def write_joints(path, q, *, force: bool = False, extra=None, precision: int = 9) -> Path:
    """Write a joint file (``q1..qN`` [deg], then ``extra`` columns), atomically.

    Parameters
    ----------
    path : str or Path
    q : array_like, shape (n, dof)
        Joint angles [rad].
    force : bool
        Overwrite an existing file.
    extra : dict of str to sequence of str, or None
        Columns passed through (e.g. from :func:`read_joints`), written after
        the joints in the dict's order.
    precision : int
        Decimals of the angles [deg].

    Returns
    -------
    Path
        The written file; :func:`read_joints` reads it back.
    """
    if not isinstance(precision, int) or precision < 0:
        raise ValueError(f"precision must be a non-negative integer, got {precision!r}")
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] < 1:
        raise ValueError(f"q must have shape (n, dof), got {q.shape}")
    n, dof = q.shape
    q_deg = np.rad2deg(_finite("q", q, (n, dof)))
    header = [f"q{i}" for i in range(1, dof + 1)]
    extra = dict(extra or {})
    cols = []
    for name, values in extra.items():
        _check_text("extra column name", name)
        if not name or _JOINT_RE.match(name) or name.startswith("#"):
            raise ValueError(f"extra column name {name!r} is empty, a joint column or a comment")
        values = list(values)
        if len(values) != n:
            raise ValueError(f"extra column {name!r} has {len(values)} values, q has {n} rows")
        cols.append([_check_text(f"extra column {name!r}", s) for s in values])
        header.append(name)
    rows = []
    for r in range(n):
        rows.append([f"{v:.{precision}f}" for v in q_deg[r]] + [c[r] for c in cols])
    return atomic_write_text(path, _csv_text(header, rows, None), force=force)
