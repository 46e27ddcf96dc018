"""A scalar volume with its physical geometry.

Conventions (used everywhere in Voxel Voyage)
---------------------------------------------
Array axis order
    ``Volume.voxels`` is indexed ``voxels[i, j, k]`` with ``i`` = column
    (DICOM x, fastest in a slice), ``j`` = row, ``k`` = slice.  Its shape is
    therefore ``(nx, ny, nz)``, the same order as ``info --json`` reports and
    as OpenVDB grid coordinates.
Patient space
    DICOM LPS in millimetres: +x towards the patient's Left, +y Posterior,
    +z Superior.  ``origin_mm`` is the LPS position of the *centre* of voxel
    (0, 0, 0); ``direction`` is a 3x3 matrix whose columns are the unit
    vectors of the i, j, k axes in LPS; ``spacing_mm`` the voxel step along
    them.  ``affine`` is the 4x4 index -> LPS matrix
    ``[[direction * spacing, origin], [0, 0, 0, 1]]``.
Blender world space
    RAS (+x Right, +y Anterior, +z Superior, so Z is up), in metres by
    default: ``world = LPS_TO_RAS @ lps_mm * scale_m_per_mm`` with
    ``scale_m_per_mm = 0.001``.  One conversion, :func:`patient_to_world`,
    and its inverse :func:`world_to_patient`, are used by every module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from .errors import GeometryError, MemoryLimitError, ValidationError
from .small_linalg import inv3, rows_times

__all__ = [
    "Volume",
    "LPS_TO_RAS",
    "DEFAULT_SCALE_M_PER_MM",
    "patient_to_world",
    "world_to_patient",
    "world_matrix_from_affine",
    "estimate_memory_bytes",
    "check_memory",
    "DEFAULT_MEMORY_CAP_BYTES",
]

Progress = Callable[[float, str], None]

#: LPS -> RAS: flip x and y.
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0])
#: Blender metres per patient millimetre.
DEFAULT_SCALE_M_PER_MM = 0.001
#: Default cap on the memory a load may take (8 GiB).
DEFAULT_MEMORY_CAP_BYTES = 8 * 1024**3


def patient_to_world(points_lps_mm, *, scale_m_per_mm: float = DEFAULT_SCALE_M_PER_MM) -> np.ndarray:
    """Map LPS millimetre points (..., 3) to Blender world coordinates (RAS, scaled)."""
    p = np.asarray(points_lps_mm, dtype=np.float64)
    return (p @ LPS_TO_RAS.T) * float(scale_m_per_mm)


def world_to_patient(points_world, *, scale_m_per_mm: float = DEFAULT_SCALE_M_PER_MM) -> np.ndarray:
    """Inverse of :func:`patient_to_world`."""
    p = np.asarray(points_world, dtype=np.float64) / float(scale_m_per_mm)
    return p @ LPS_TO_RAS.T  # LPS_TO_RAS is its own inverse


def world_matrix_from_affine(affine_lps: np.ndarray, *, scale_m_per_mm: float = DEFAULT_SCALE_M_PER_MM) -> np.ndarray:
    """4x4 index -> Blender world matrix from a 4x4 index -> LPS affine."""
    m = np.eye(4)
    m[:3, :3] = LPS_TO_RAS * scale_m_per_mm
    return m @ np.asarray(affine_lps, dtype=np.float64)


def estimate_memory_bytes(shape: Sequence[int], dtype, *, working_copies: float = 1.0) -> int:
    """Bytes needed to hold a volume of ``shape`` and ``dtype``.

    ``working_copies`` counts extra full-size buffers a step needs (a reader
    that decodes into int16 and rescales into float32 needs about 1 + 2).
    """
    n = 1
    for s in shape:
        n *= int(s)
    return int(math.ceil(n * np.dtype(dtype).itemsize * float(working_copies)))


def check_memory(shape, dtype, *, cap_bytes: int | None, path=None, working_copies: float = 1.0) -> int:
    """Raise :class:`MemoryLimitError` when the estimate exceeds ``cap_bytes``; return the estimate."""
    need = estimate_memory_bytes(shape, dtype, working_copies=working_copies)
    if cap_bytes is not None and need > cap_bytes:
        raise MemoryLimitError(
            f"volume {tuple(int(s) for s in shape)} {np.dtype(dtype).name} needs about "
            f"{need / 2**20:.0f} MiB, above the cap of {cap_bytes / 2**20:.0f} MiB",
            path=path,
        )
    return need


def _as_vec3(value, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,):
        raise GeometryError(f"{name} must have 3 components, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise GeometryError(f"{name} must be finite, got {v.tolist()}")
    return v


@dataclass(eq=False)
class Volume:
    """Voxels plus geometry.  See the module docstring for conventions.

    Parameters
    ----------
    voxels : ndarray, shape (nx, ny, nz)
        Scalar values (HU for CT).  Integer or floating dtype; floating
        values must be finite.
    spacing_mm : 3 floats
        Voxel step along i, j, k; each strictly positive.
    origin_mm : 3 floats, optional
        LPS position of voxel (0, 0, 0).  Default 0.
    direction : 3x3, optional
        Columns are the unit i, j, k axes in LPS.  Default identity.
    modality, units : str
        DICOM modality ("CT", "MR", ...) and value units ("HU" for CT).
    metadata : dict
        Free-form facts about the source (series UID, description, path...).
    """

    voxels: np.ndarray
    spacing_mm: tuple
    origin_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    modality: str = "OT"
    units: str = ""
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        vox = np.asarray(self.voxels)
        if vox.ndim != 3:
            raise GeometryError(f"a volume needs 3 axes, got shape {vox.shape}")
        if min(vox.shape) < 1:
            raise GeometryError(f"a volume cannot have an empty axis, got shape {vox.shape}")
        if vox.dtype.kind not in "iuf" and vox.dtype != np.bool_:
            raise ValidationError(f"voxels must be numeric, got dtype {vox.dtype}")
        if vox.dtype.kind == "f":
            bad = int(np.count_nonzero(~np.isfinite(vox)))
            if bad:
                raise ValidationError(f"{bad} voxel(s) are NaN or infinite")
        sp = _as_vec3(self.spacing_mm, "spacing_mm")
        if np.any(sp <= 0):
            raise GeometryError(f"spacing must be positive, got {sp.tolist()} mm")
        d = np.asarray(self.direction, dtype=np.float64)
        if d.shape != (3, 3) or not np.all(np.isfinite(d)):
            raise GeometryError(f"direction must be a finite 3x3 matrix, got shape {d.shape}")
        norms = np.linalg.norm(d, axis=0)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            raise GeometryError(f"direction columns must be unit vectors, norms {norms.tolist()}")
        if abs(abs(np.linalg.det(d)) - 1.0) > 1e-3:
            raise GeometryError("direction axes are not orthogonal")
        self.voxels = vox
        self.spacing_mm = tuple(float(x) for x in sp)
        self.origin_mm = _as_vec3(self.origin_mm, "origin_mm")
        self.direction = d / norms
        self.modality = str(self.modality)
        self.units = str(self.units)
        self.metadata = dict(self.metadata)

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple:
        """(nx, ny, nz)."""
        return tuple(int(s) for s in self.voxels.shape)

    @property
    def affine(self) -> np.ndarray:
        """4x4 index (i, j, k, 1) -> LPS millimetres."""
        a = np.eye(4)
        a[:3, :3] = self.direction * np.asarray(self.spacing_mm)[None, :]
        a[:3, 3] = self.origin_mm
        return a

    @property
    def extent_mm(self) -> np.ndarray:
        """Physical size along i, j, k counted voxel edge to edge (shape * spacing)."""
        return np.asarray(self.shape, dtype=np.float64) * np.asarray(self.spacing_mm)

    @property
    def nbytes(self) -> int:
        return int(self.voxels.nbytes)

    def index_to_patient(self, ijk) -> np.ndarray:
        """Continuous voxel indices (..., 3) -> LPS millimetres (..., 3)."""
        ijk = np.asarray(ijk, dtype=np.float64)
        a = self.affine
        return rows_times(ijk, a[:3, :3].T) + a[:3, 3]

    def patient_to_index(self, lps_mm) -> np.ndarray:
        """LPS millimetres (..., 3) -> continuous voxel indices (..., 3)."""
        p = np.asarray(lps_mm, dtype=np.float64) - self.origin_mm
        return rows_times(p, inv3(self.affine[:3, :3]).T)

    def world_matrix(self, *, scale_m_per_mm: float = DEFAULT_SCALE_M_PER_MM) -> np.ndarray:
        """4x4 index -> Blender world (RAS, metres by default)."""
        return world_matrix_from_affine(self.affine, scale_m_per_mm=scale_m_per_mm)

    def index_to_world(self, ijk, *, scale_m_per_mm: float = DEFAULT_SCALE_M_PER_MM) -> np.ndarray:
        return patient_to_world(self.index_to_patient(ijk), scale_m_per_mm=scale_m_per_mm)

    def world_to_index(self, xyz, *, scale_m_per_mm: float = DEFAULT_SCALE_M_PER_MM) -> np.ndarray:
        return self.patient_to_index(world_to_patient(xyz, scale_m_per_mm=scale_m_per_mm))

    def corners_patient(self) -> np.ndarray:
        """The 8 voxel-centre corners of the grid in LPS mm, shape (8, 3)."""
        n = np.asarray(self.shape) - 1
        c = np.array([[i, j, k] for i in (0, n[0]) for j in (0, n[1]) for k in (0, n[2])], dtype=np.float64)
        return self.index_to_patient(c)

    # ------------------------------------------------------------------ values
    def value_range(self) -> tuple:
        return float(self.voxels.min()), float(self.voxels.max())

    def window(self, *, level: float, width: float) -> np.ndarray:
        """Window/level to float32 in [0, 1]: ``(v - (level - width/2)) / width``, clipped."""
        if not (np.isfinite(level) and np.isfinite(width)) or width <= 0:
            raise ValidationError(f"window width must be positive and finite, got level={level}, width={width}")
        lo = level - width / 2.0
        out = (self.voxels.astype(np.float32) - np.float32(lo)) * np.float32(1.0 / width)
        np.clip(out, 0.0, 1.0, out=out)
        return out

    def with_voxels(self, voxels: np.ndarray, **changes) -> "Volume":
        """A copy of this volume's geometry and metadata around new voxels."""
        kw = dict(
            spacing_mm=self.spacing_mm,
            origin_mm=self.origin_mm.copy(),
            direction=self.direction.copy(),
            modality=self.modality,
            units=self.units,
            metadata=dict(self.metadata),
        )
        kw.update(changes)
        return Volume(voxels, **kw)

    # ------------------------------------------------------------------ resampling
    def crop(self, lo_ijk: Sequence[int], hi_ijk: Sequence[int]) -> "Volume":
        """Sub-volume ``voxels[lo:hi]`` (half-open, clipped to the grid) keeping world positions."""
        lo = np.clip(np.asarray(lo_ijk, dtype=int), 0, self.shape)
        hi = np.clip(np.asarray(hi_ijk, dtype=int), 0, self.shape)
        if np.any(hi <= lo):
            raise GeometryError(f"crop box {lo.tolist()}..{hi.tolist()} is empty inside shape {self.shape}")
        vox = self.voxels[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        return self.with_voxels(vox, origin_mm=self.index_to_patient(lo.astype(float)))

    def crop_mm(self, lo_lps_mm, hi_lps_mm, *, margin_voxels: int = 0) -> "Volume":
        """Crop to the voxels whose centres fall in an LPS box (any corner order)."""
        corners = np.array([[x, y, z] for x in (lo_lps_mm[0], hi_lps_mm[0])
                            for y in (lo_lps_mm[1], hi_lps_mm[1]) for z in (lo_lps_mm[2], hi_lps_mm[2])])
        idx = self.patient_to_index(corners)
        lo = np.floor(idx.min(axis=0)).astype(int) - margin_voxels
        hi = np.ceil(idx.max(axis=0)).astype(int) + 1 + margin_voxels
        return self.crop(lo, hi)

    def resample_isotropic(self, *, spacing_mm: float | None = None, order: int = 1,
                           progress: Progress | None = None) -> "Volume":
        """Resample to isotropic voxels along the volume's own axes.

        ``spacing_mm`` defaults to the finest current spacing.  When an axis
        shrinks (new spacing larger than old) a Gaussian pre-filter with
        ``sigma = (factor - 1) / 2`` voxels removes aliasing first.  The
        physical position of voxel (0, 0, 0) is kept; the grid covers the
        same voxel-centre extent.  Output is float32.
        """
        from scipy import ndimage

        if spacing_mm is None:
            spacing_mm = min(self.spacing_mm)
        spacing_mm = float(spacing_mm)
        if not np.isfinite(spacing_mm) or spacing_mm <= 0:
            raise ValidationError(f"resample spacing must be positive, got {spacing_mm}")
        if order not in (0, 1, 3):
            raise ValidationError(f"interpolation order must be 0, 1 or 3, got {order}")
        old = np.asarray(self.spacing_mm)
        factor = spacing_mm / old  # old voxels per new voxel
        n_old = np.asarray(self.shape)
        n_new = np.floor((n_old - 1) * old / spacing_mm + 1e-9).astype(int) + 1
        check_memory(n_new, np.float32, cap_bytes=DEFAULT_MEMORY_CAP_BYTES, path=self.metadata.get("path"))
        if progress:
            progress(0.0, "resampling")
        data = self.voxels.astype(np.float32, copy=False)
        sigma = np.where(factor > 1.0, (factor - 1.0) / 2.0, 0.0)
        if np.any(sigma > 0):
            data = ndimage.gaussian_filter(data, sigma=sigma, mode="nearest")
        if progress:
            progress(0.4, "resampling")
        out = ndimage.affine_transform(
            data, matrix=factor, offset=0.0, output_shape=tuple(int(n) for n in n_new),
            order=order, mode="nearest", output=np.float32, prefilter=(order == 3),
        )
        if progress:
            progress(1.0, "resampled")
        return self.with_voxels(out, spacing_mm=(spacing_mm,) * 3)
