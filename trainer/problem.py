"""The geometric identification problem: residuals and their analytic Jacobian.

One :class:`IdentificationProblem` turns measurements of any kind (point,
pose, smr3, distance) into a whitened residual vector ``r(x)`` over the free
parameters ``x`` and its Jacobian. Every solver (Levenberg–Marquardt here,
the global solvers of :mod:`trainer.solvers`) works on this one object.

Parameters are the robot's flat vector (:func:`runtime.robot.param_names`:
per joint ``alpha, a, theta, d``; base; tool) followed, for distance data,
by the anchor ``anchor_x, anchor_y, anchor_z`` [m] in the base frame.

Residuals (each divided by its standard deviation, so they are unit-free):

- point: ``p_model(q) - p_measured`` (3 per row);
- pose, smr3: position as above, and the rotation vector of
  ``R_model R_measured^T`` divided by the angular std (3 + 3 per row);
- distance: ``|p_model(q) - anchor| - L`` (1 per row).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runtime.errors import InputError
from runtime.kinematics import frames, identification_jacobian
from runtime.measurements import Measurements
from runtime.robot import RobotModel
from runtime.transforms import euler_xyz_to_matrix, rotvec_from_matrix, skew

__all__ = ["IdentificationProblem", "candidate_parameters", "ANCHOR_PARAMS"]

ANCHOR_PARAMS = ("anchor_x", "anchor_y", "anchor_z")


def candidate_parameters(robot: RobotModel, kind: str) -> tuple[list[str], dict[str, str]]:
    """Parameters the data kind can in principle inform, and why the others are fixed.

    Returns
    -------
    names : list of str
        Candidate free parameters (identifiability analysis may drop more).
    fixed : dict
        name -> reason, for parameters excluded by the kind of data.
    """
    names = robot.param_names()
    fixed: dict[str, str] = {}
    if kind in ("point", "distance"):
        for n in ("tool_rx", "tool_ry", "tool_rz"):
            fixed[n] = f"{kind} data measure a point, not the tool orientation"
    if kind == "distance":
        for n in names:
            if n.startswith("base_"):
                fixed[n] = "distance data carry no frame: the anchor takes the place of the base"
    cand = [n for n in names if n not in fixed]
    if kind == "distance":
        cand += list(ANCHOR_PARAMS)
    return cand, fixed


def _left_jacobian_inv(phi: np.ndarray) -> np.ndarray:
    """Inverse left Jacobian of SO(3) at rotation vectors ``phi`` (n, 3), shape (n, 3, 3)."""
    th = np.linalg.norm(phi, axis=1)[:, None, None]
    K = skew(phi)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    c = np.where(small, 1.0 / 12.0, 1.0 / ths**2 - (1.0 + np.cos(ths)) / (2.0 * ths * np.sin(ths)))
    return np.eye(3) - 0.5 * K + c * (K @ K)


def _is_angle(name: str) -> bool:
    base = name.split("_")[-1]
    return base.startswith(("alpha", "theta")) or base in ("rx", "ry", "rz")


@dataclass
class IdentificationProblem:
    """Whitened residuals of measurements against a robot model.

    Parameters
    ----------
    robot : RobotModel
        The model at the starting point (nominal, with a registered base).
    data : Measurements
    free : list of str
        Names of the free parameters (robot parameter names and, for
        distance data, anchor names), in the order of ``x``.
    anchor : ndarray, shape (3,), optional
        Starting anchor for distance data [m].
    rot_sigma_rad : float
        Std of measured orientations (pose data) [rad]; for smr3 data
        it is derived from the SMR spacing when not given.
    """

    robot: RobotModel
    data: Measurements
    free: list
    anchor: np.ndarray | None = None
    rot_sigma_rad: float | None = None

    def __post_init__(self):
        d = self.data
        if d.dof != self.robot.dof:
            raise InputError(
                f"{d.source}: has joint columns q1..q{d.dof} but robot {self.robot.name} has {self.robot.dof} joints"
            )
        self._all = self.robot.param_names() + list(ANCHOR_PARAMS)
        self.v0 = np.concatenate([self.robot.to_vector(), np.zeros(3) if self.anchor is None else self.anchor])
        unknown = [n for n in self.free if n not in self._all]
        if unknown:
            raise ValueError(f"unknown parameter name(s): {unknown}")
        self.idx = np.array([self._all.index(n) for n in self.free], dtype=int)
        self.sigma = np.asarray(d.sigma, dtype=np.float64)
        if d.kind in ("pose", "smr3"):
            if self.rot_sigma_rad is None:
                if d.kind == "smr3" and d.smr is not None:
                    spacing = np.mean(np.linalg.norm(d.smr[:, 1] - d.smr[:, 0], axis=1))
                    self.rot_sigma_rad = float(np.sqrt(2.0) * np.mean(self.sigma) / max(spacing, 1e-3))
                else:
                    self.rot_sigma_rad = float(np.deg2rad(0.01))
        self._cache_key = None
        self._cache = None

    # -- parameter vectors -----------------------------------------------------
    @property
    def n_free(self) -> int:
        return int(self.idx.size)

    @property
    def x0(self) -> np.ndarray:
        return self.v0[self.idx].copy()

    def full_vector(self, x) -> np.ndarray:
        v = self.v0.copy()
        v[self.idx] = x
        return v

    def model(self, x) -> RobotModel:
        """The robot model at free parameters ``x``."""
        return self.robot.with_vector(self.full_vector(x)[: self.robot.n_params])

    def anchor_at(self, x) -> np.ndarray | None:
        if self.data.kind != "distance":
            return None
        return self.full_vector(x)[self.robot.n_params :]

    def units(self) -> list[str]:
        """File unit of each free parameter ('deg' or 'mm')."""
        return ["deg" if _is_angle(n) else "mm" for n in self.free]

    @property
    def residuals_per_row(self) -> int:
        return {"point": 3, "pose": 6, "smr3": 6, "distance": 1}[self.data.kind]

    # -- evaluation ------------------------------------------------------------
    def _evaluate(self, x, want_jac: bool):
        key = (np.asarray(x, dtype=np.float64).tobytes(), want_jac)
        if self._cache_key is not None and (self._cache_key[0] == key[0]) and (self._cache_key[1] or not want_jac):
            return self._cache
        v = self.full_vector(x)
        model = self.robot.with_vector(v[: self.robot.n_params])
        d = self.data
        F = frames(model, d.q)
        Tf = F[:, -1]
        R_tool = Tf[:, :3, :3] @ model.T_flange_tool[:3, :3]
        p = Tf[:, :3, :3] @ model.T_flange_tool[:3, 3] + Tf[:, :3, 3]
        Jid = identification_jacobian(model, d.q, F=F) if want_jac else None
        s = self.sigma[:, None]
        if d.kind == "point":
            r = ((p - d.p) / s).ravel()
            J = (Jid[:, :3, :] / s[:, :, None]).reshape(-1, Jid.shape[2]) if want_jac else None
        elif d.kind in ("pose", "smr3"):
            rp = (p - d.p) / s
            phi = rotvec_from_matrix(R_tool @ np.swapaxes(d.R, -1, -2))
            rr = phi / self.rot_sigma_rad
            r = np.concatenate([rp, rr], axis=1).ravel()
            if want_jac:
                Jp = Jid[:, :3, :] / s[:, :, None]
                # d log(R Rm^T) = Jl^-1(phi) d omega (exact, not only near phi = 0)
                Jr = (_left_jacobian_inv(phi) @ Jid[:, 3:, :]) / self.rot_sigma_rad
                J = np.concatenate([Jp, Jr], axis=1).reshape(-1, Jid.shape[2])
            else:
                J = None
        else:  # distance
            a = v[self.robot.n_params :]
            diff = p - a
            dist = np.linalg.norm(diff, axis=1)
            r = (dist - d.L) / self.sigma
            if want_jac:
                u = diff / dist[:, None]
                Jr = np.einsum("ni,nik->nk", u, Jid[:, :3, :])
                J = np.concatenate([Jr, -u], axis=1) / self.sigma[:, None]
            else:
                J = None
        if J is not None and d.kind != "distance":
            J = np.concatenate([J, np.zeros((J.shape[0], 3))], axis=1)  # anchor columns
        out = (r, J)
        self._cache_key, self._cache = key, out
        return out

    def residuals(self, x) -> np.ndarray:
        """Whitened residual vector, shape (m,)."""
        return self._evaluate(x, False)[0]

    def jacobian(self, x) -> np.ndarray:
        """Jacobian of :meth:`residuals` w.r.t. the free parameters, shape (m, n_free)."""
        return self._evaluate(x, True)[1][:, self.idx]

    def jacobian_all(self, x, names) -> np.ndarray:
        """Jacobian w.r.t. arbitrary parameter names (for the identifiability analysis)."""
        J = self._evaluate(x, True)[1]
        return J[:, [self._all.index(n) for n in names]]

    def cost(self, x) -> float:
        """Half the sum of squared whitened residuals (scipy's convention)."""
        r = self.residuals(x)
        return 0.5 * float(r @ r)

    def row_errors_m(self, x) -> np.ndarray:
        """Per-row error in metres (3D position error, or length error for distance), shape (n,)."""
        r = self.residuals(x).reshape(len(self.data), self.residuals_per_row)
        if self.data.kind == "distance":
            return np.abs(r[:, 0]) * self.sigma
        return np.linalg.norm(r[:, :3], axis=1) * self.sigma

    def batch_cost(self, X, *, chunk: int = 64) -> np.ndarray:
        """Cost of many candidate parameter vectors (for population solvers).

        Vectorised over the candidates as well as the measurements (see
        :func:`_batch_tool`); equal to ``[self.cost(x) for x in X]``.

        Parameters
        ----------
        X : array_like, shape (k, n_free)
            Candidate free-parameter vectors (units of ``x``: m, rad).
        chunk : int
            Candidates evaluated together (bounds the memory to about
            ``chunk * len(data) * 200`` bytes).

        Returns
        -------
        cost : ndarray, shape (k,)
        """
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if X.ndim != 2 or X.shape[1] != self.n_free:
            raise ValueError(f"X must have shape (k, {self.n_free}), got {X.shape}")
        out = np.empty(len(X))
        for s in range(0, len(X), chunk):
            V = np.repeat(self.v0[None, :], len(X[s : s + chunk]), axis=0)
            V[:, self.idx] = X[s : s + chunk]
            r = self._batch_residuals(V)
            out[s : s + chunk] = 0.5 * np.einsum("km,km->k", r, r)
        return out

    def _batch_residuals(self, V) -> np.ndarray:
        """Whitened residuals of full parameter vectors ``V`` (k, n_params + 3), shape (k, m)."""
        d = self.data
        nr = self.robot.n_params
        R_tool, p = _batch_tool(self.robot, V[:, :nr], d.q, want_rotation=d.kind in ("pose", "smr3"))
        k = len(V)
        if d.kind == "point":
            return ((p - d.p) / self.sigma[:, None]).reshape(k, -1)
        if d.kind == "distance":
            dist = np.linalg.norm(p - V[:, None, nr:], axis=-1)
            return (dist - d.L) / self.sigma
        rp = (p - d.p) / self.sigma[:, None]
        rr = rotvec_from_matrix(R_tool @ np.swapaxes(d.R, -1, -2)) / self.rot_sigma_rad
        return np.concatenate([rp, rr], axis=-1).reshape(k, -1)


def _batch_tool(robot: RobotModel, V, q, *, want_rotation: bool):
    """Tool points (and orientations) for many parameter vectors at once.

    A second implementation of the forward kinematics, independent of
    :mod:`runtime.kinematics`: each link is applied to the columns of the
    running rotation and its translation (``R RotZ(theta)`` mixes columns
    0 and 1, ``TransZ(d)`` adds ``d`` times column 2, ...), so no 4x4
    products are formed. The tests hold it to :meth:`IdentificationProblem.cost`.

    Parameters
    ----------
    robot : RobotModel
        Convention, joint signs and the number of joints (its parameter values are not used).
    V : ndarray, shape (k, 4 * dof + 12)
        Robot parameter vectors (order of :func:`runtime.robot.param_names`).
    q : ndarray, shape (n, dof)
        Joint angles [rad].

    Returns
    -------
    R_tool : ndarray, shape (k, n, 3, 3), or None unless ``want_rotation``
    p : ndarray, shape (k, n, 3)
        Tool points in the world frame [m].
    """
    dof = robot.dof
    J = V[:, : 4 * dof].reshape(-1, dof, 4)
    alpha, a, theta_off, dd = (J[:, :, i] for i in range(4))
    b0 = 4 * dof
    Rb = euler_xyz_to_matrix(V[:, b0 + 3 : b0 + 6])  # (k, 3, 3)
    tb = V[:, b0 : b0 + 3]
    Rt = euler_xyz_to_matrix(V[:, b0 + 9 : b0 + 12])
    tt = V[:, b0 + 6 : b0 + 9]
    n = q.shape[0]
    k = V.shape[0]
    shape = (k, n, 3)
    c0 = np.broadcast_to(Rb[:, None, :, 0], shape)
    c1 = np.broadcast_to(Rb[:, None, :, 1], shape)
    c2 = np.broadcast_to(Rb[:, None, :, 2], shape)
    t = np.broadcast_to(tb[:, None, :], shape)
    th = robot.sign * q  # (n, dof)
    mdh = robot.convention == "mdh"
    for i in range(dof):
        ang = th[None, :, i] + theta_off[:, None, i]  # (k, n)
        ct, st = np.cos(ang)[..., None], np.sin(ang)[..., None]
        ca, sa = np.cos(alpha[:, i])[:, None, None], np.sin(alpha[:, i])[:, None, None]
        ai, di = a[:, i][:, None, None], dd[:, i][:, None, None]
        if mdh:  # RotX(alpha) TransX(a) RotZ(theta) TransZ(d)
            c1, c2 = ca * c1 + sa * c2, ca * c2 - sa * c1
            t = t + ai * c0
            c0, c1 = ct * c0 + st * c1, ct * c1 - st * c0
            t = t + di * c2
        else:  # RotZ(theta) TransZ(d) TransX(a) RotX(alpha)
            c0, c1 = ct * c0 + st * c1, ct * c1 - st * c0
            t = t + di * c2 + ai * c0
            c1, c2 = ca * c1 + sa * c2, ca * c2 - sa * c1
    p = t + c0 * tt[:, None, 0:1] + c1 * tt[:, None, 1:2] + c2 * tt[:, None, 2:3]
    if not want_rotation:
        return None, p
    Rf = np.stack([c0, c1, c2], axis=-1)  # (k, n, 3, 3), columns
    return Rf @ Rt[:, None], p
