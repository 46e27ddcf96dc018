"""Small linear algebra without LAPACK or BLAS: 3x3 inverses and products of many short rows.

``np.linalg.inv`` on a 3x3 matrix goes through LAPACK, and OpenBLAS wakes its thread pool for it:
the woken threads then spin for a while, about 0.1 s of CPU time per render on the bench machine,
taken from whatever else runs on the other core (a second render worker, Blender).  Geometry
only ever inverts 3x3 affine parts, so the adjugate formula does it here; products of hundreds of
thousands of short rows (rays, points) with a 3x3 matrix would wake the pool the same way, so they
go through ``einsum``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["inv3", "rows_times", "rows_dot"]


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


def rows_times(x, m) -> np.ndarray:
    """``x @ m`` for many short rows (``x`` (..., k), ``m`` (k, n)) without BLAS."""
    return np.einsum("...k,kn->...n", np.asarray(x), np.asarray(m))


def rows_dot(x, v) -> np.ndarray:
    """``x @ v`` for many short rows and one vector ``v`` (k,), without BLAS."""
    return np.einsum("...k,k->...", np.asarray(x), np.asarray(v))
