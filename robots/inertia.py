"""Rigid-body inertia checks and the folding of several rigid parts into one body (float64)."""
from __future__ import annotations

import numpy as np

# relative slack on the triangle inequality so that ideal thin rods / flat plates (equality) pass
_TRIANGLE_RTOL = 1e-9


def inertia_problem(inertia: np.ndarray) -> str | None:
    """Why a COM inertia [3, 3] is not physical (None when it is).

    Physical means: symmetric, positive definite, and the principal moments obey the triangle
    inequality I1 + I2 >= I3 for every ordering (a rigid body's mass lies in 3-D space).
    """
    I = np.asarray(inertia, dtype=np.float64)
    if I.shape != (3, 3) or not np.all(np.isfinite(I)):
        return "inertia must be a finite 3x3 matrix"
    if not np.allclose(I, I.T, rtol=0.0, atol=1e-12 * max(1.0, float(np.abs(I).max()))):
        return "inertia is not symmetric"
    moments = np.linalg.eigvalsh(0.5 * (I + I.T))
    if moments[0] <= 0.0:
        return f"inertia is not positive definite (principal moments {moments.tolist()})"
    if moments[0] + moments[1] < moments[2] * (1.0 - _TRIANGLE_RTOL):
        return f"principal moments {moments.tolist()} violate the triangle inequality I1 + I2 >= I3"
    return None


def combine_parts(masses, coms, inertias) -> tuple[float, np.ndarray, np.ndarray]:
    """Fold rigid parts expressed in one common frame into a single body.

    masses [K], coms [K, 3], inertias [K, 3, 3] (each about its own COM, axes of the common frame).
    Returns (total mass, COM [3], inertia about the combined COM [3, 3]) by the parallel-axis
    theorem: I = sum_k I_k + m_k (|r_k|^2 E - r_k r_k^T), r_k = com_k - com.
    """
    m = np.asarray(masses, dtype=np.float64).reshape(-1)
    c = np.asarray(coms, dtype=np.float64).reshape(-1, 3)
    Ik = np.asarray(inertias, dtype=np.float64).reshape(-1, 3, 3)
    total = float(m.sum())
    if total <= 0.0:
        return 0.0, np.zeros(3), np.zeros((3, 3))
    com = (m[:, None] * c).sum(0) / total
    r = c - com
    shift = m[:, None, None] * ((r * r).sum(1)[:, None, None] * np.eye(3) - r[:, :, None] * r[:, None, :])
    inertia = (Ik + shift).sum(0)
    return total, com, 0.5 * (inertia + inertia.T)


def rotate_inertia(inertia: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Inertia [3, 3] expressed in a frame rotated by R [3, 3] (new = R I R^T)."""
    return R @ inertia @ R.T
