"""Small float64 numpy helpers for homogeneous transforms (URDF conventions)."""
from __future__ import annotations

import numpy as np


def rpy_to_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) @ Ry(pitch) @ Rx(roll). Returns [3, 3]."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def make_transform(xyz, rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
    """[4, 4] pose from a translation [3] and URDF rpy [3]."""
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(rpy)
    T[:3, 3] = np.asarray(xyz, dtype=np.float64)
    return T


def axis_angle_matrix(axis, angle) -> np.ndarray:
    """Rodrigues rotation [..., 3, 3] about a unit `axis` [3] by `angle` [...] (numpy)."""
    a = np.asarray(axis, dtype=np.float64)
    ang = np.asarray(angle, dtype=np.float64)[..., None, None]
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(ang) * K + (1.0 - np.cos(ang)) * (K @ K)
