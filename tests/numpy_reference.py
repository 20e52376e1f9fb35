"""Test helper: float64 numpy references shared by tests in several folders."""

import numpy as np


def quat_to_matrix(q):
    """(3, 3) float64 rotation of the quaternion q = (w, x, y, z), normalized first."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
