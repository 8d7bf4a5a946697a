"""Synthetic robots shared by the kinematics and IK tests.

Tables with small offsets so nothing is special, base moved and turned, tool
offset and turned: the general case the built-in robots do not cover.
"""

import numpy as np

from runtime.robot import RobotModel
from runtime.transforms import xyz_rpy_to_T

D = np.deg2rad


def synthetic_7r() -> RobotModel:
    """A 7-joint modified-DH arm (iiwa-like layout with small offsets), base moved and turned."""
    return RobotModel(
        name="synthetic-7r-mdh",
        convention="mdh",
        alpha=D([0, -90, 90, 90, -90, -90, 90]),
        a=[0.0, 0.01, 0.0, -0.02, 0.0, 0.015, 0.0],
        d=[0.36, 0.0, 0.42, 0.0, 0.40, 0.0, 0.126],
        theta_offset=D([0, 5, 0, -3, 0, 2, 0]),
        sign=[1, -1, 1, 1, -1, 1, 1],
        limits=D([[-170, 170], [-120, 120], [-170, 170], [-120, 120], [-170, 170], [-120, 120], [-175, 175]]),
        T_flange_tool=xyz_rpy_to_T([0.01, -0.02, 0.15], [0.1, -0.2, 0.3]),
        T_world_base=xyz_rpy_to_T([1.0, -0.5, 0.2], [0.2, -0.1, 0.7]),
    )


def synthetic_6r_dh() -> RobotModel:
    """A 6-joint standard-DH arm (UR10-like table), base moved and turned."""
    return RobotModel(
        name="synthetic-6r-dh",
        convention="dh",
        alpha=D([90, 0, 0, 90, -90, 0]),
        a=[0.0, -0.612, -0.5723, 0.0, 0.0, 0.0],
        d=[0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922],
        theta_offset=D([0, -90, 0, -90, 0, 0]),
        sign=[1, 1, -1, 1, 1, -1],
        limits=np.tile(D([-360.0, 360.0]), (6, 1)),
        T_flange_tool=xyz_rpy_to_T([0.0, 0.03, 0.1], [0.3, 0.0, -0.4]),
        T_world_base=xyz_rpy_to_T([-0.3, 2.0, 0.5], [0.0, 0.3, -1.2]),
    )
