"""3x3 matrix inverse in closed form, without LAPACK.

``np.linalg.inv`` on a 3x3 matrix goes through LAPACK, and OpenBLAS wakes its thread pool for it:
the woken threads then spin for a while, about 0.1 s of CPU time per render on the bench machine,
taken from whatever else runs on the other core (a second render worker, Blender).  Geometry
only ever inverts 3x3 affine parts, so the adjugate formula does it here.
"""

from __future__ import annotations

import numpy as np

__all__ = ["inv3"]


def inv3(m) -> np.ndarray:
    """Inverse of a 3x3 matrix (float64) by the adjugate; ``np.linalg.LinAlgError`` when singular.

    Agrees with ``np.linalg.inv`` to rounding (see tests/test_small_linalg.py).
    """
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (3, 3):
        raise ValueError(f"inv3 needs a 3x3 matrix, got shape {a.shape}")
    c00 = a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]
    c01 = a[1, 2] * a[2, 0] - a[1, 0] * a[2, 2]
    c02 = a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]
    det = a[0, 0] * c00 + a[0, 1] * c01 + a[0, 2] * c02
    scale = float(np.max(np.abs(a)))
    if not np.isfinite(det) or scale == 0.0 or abs(det) <= 1e-14 * scale ** 3:
        raise np.linalg.LinAlgError("Singular matrix")
    adj = np.array([
        [c00, a[0, 2] * a[2, 1] - a[0, 1] * a[2, 2], a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]],
        [c01, a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0], a[0, 2] * a[1, 0] - a[0, 0] * a[1, 2]],
        [c02, a[0, 1] * a[2, 0] - a[0, 0] * a[2, 1], a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]],
    ])
    return adj / det
