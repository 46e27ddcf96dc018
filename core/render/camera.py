"""Cameras in patient millimetres (LPS) and the rays they shoot.

Image conventions
-----------------
``image[row, col]``: row 0 is the top of the picture, col 0 its left edge;
pixel ``(row, col)`` has its centre at continuous pixel coordinates
``(x, y) = (col + 0.5, row + 0.5)``.  The camera frame is ``forward`` (from
the camera into the scene), ``up`` (towards the top of the picture) and
``right = forward x up`` (towards the right edge), all unit vectors in LPS.

Standard views (:func:`view_camera`) follow radiological display habits:

* ``ap``: seen from the front (camera anterior, looking posteriorly), head
  up; the patient's right is on the image left, like a radiograph or a
  coronal slice.
* ``pa``: seen from behind, head up (the patient's right on the image right).
* ``lateral``: a left lateral, seen from the patient's left, head up,
  anterior on the image left (as the sagittal slices of
  :mod:`voxel_voyage.core.display`).
* ``axial``: seen from the feet, anterior up, the patient's right on the
  image left (as axial slices).

``azimuth``/``elevation`` start from ``ap``: azimuth turns the camera about
the patient's superior axis towards the patient's left (90 = ``lateral``),
elevation lifts it towards the head (90 = looking down from above).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import GeometryError, ValidationError
from ..small_linalg import rows_dot
from ..volume import Volume

__all__ = ["Camera", "view_camera", "VIEWS", "view_direction"]

#: Named views: (direction from the target to the camera, image-up vector), LPS.
VIEWS = {
    "ap": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    "anterior": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    "pa": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "posterior": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "lateral": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "left": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "right": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "axial": ((0.0, 0.0, -1.0), (0.0, -1.0, 0.0)),
    "inferior": ((0.0, 0.0, -1.0), (0.0, -1.0, 0.0)),
    "superior": ((0.0, 0.0, 1.0), (0.0, -1.0, 0.0)),
}


def _unit(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise GeometryError(f"{name} must be 3 finite numbers, got {np.asarray(v).tolist()}")
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        raise GeometryError(f"{name} must not be the zero vector")
    return a / n


@dataclass(frozen=True)
class Camera:
    """An orthographic or perspective pinhole camera in LPS millimetres.

    Parameters
    ----------
    position_mm : 3 floats
        Eye (perspective) or centre of the image plane (orthographic), LPS mm.
    look_at_mm : 3 floats
        A point the camera looks at; ``forward`` points from position to it.
    up : 3 floats
        Approximate image-up direction; made orthogonal to ``forward``.
    projection : ``"orthographic"`` or ``"perspective"``
    width_mm : float
        Orthographic: physical width of the image (height follows the aspect).
    fov_deg : float
        Perspective: vertical field of view in degrees (0 < fov < 170).
    image_size : (width_px, height_px)
    """

    position_mm: tuple
    look_at_mm: tuple
    up: tuple = (0.0, 0.0, 1.0)
    projection: str = "orthographic"
    width_mm: float | None = None
    fov_deg: float | None = None
    image_size: tuple = (512, 512)
    _frame: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        pos = np.asarray(self.position_mm, dtype=np.float64).reshape(-1)
        at = np.asarray(self.look_at_mm, dtype=np.float64).reshape(-1)
        if pos.shape != (3,) or at.shape != (3,) or not (np.all(np.isfinite(pos)) and np.all(np.isfinite(at))):
            raise GeometryError("camera position and look-at must be 3 finite numbers each")
        fwd = at - pos
        if np.linalg.norm(fwd) < 1e-9:
            raise GeometryError("camera position and look-at point coincide")
        fwd = fwd / np.linalg.norm(fwd)
        up = _unit(self.up, "camera up")
        right = np.cross(fwd, up)
        if np.linalg.norm(right) < 1e-6:
            raise GeometryError("camera up vector is parallel to the viewing direction")
        right /= np.linalg.norm(right)
        up_o = np.cross(right, fwd)
        if self.projection not in ("orthographic", "perspective"):
            raise ValidationError(f"projection must be 'orthographic' or 'perspective', got {self.projection!r}")
        size = tuple(int(s) for s in np.asarray(self.image_size).reshape(-1))
        if len(size) != 2 or min(size) < 1 or max(size) > 16384:
            raise ValidationError(f"image size must be (width, height) in 1..16384 pixels, got {self.image_size!r}")
        if self.projection == "orthographic":
            if self.width_mm is None or not np.isfinite(self.width_mm) or self.width_mm <= 0:
                raise ValidationError(f"an orthographic camera needs a positive width_mm, got {self.width_mm!r}")
        else:
            if self.fov_deg is None or not np.isfinite(self.fov_deg) or not (0.0 < self.fov_deg < 170.0):
                raise ValidationError(f"a perspective camera needs 0 < fov_deg < 170, got {self.fov_deg!r}")
        object.__setattr__(self, "position_mm", tuple(float(x) for x in pos))
        object.__setattr__(self, "look_at_mm", tuple(float(x) for x in at))
        object.__setattr__(self, "image_size", size)
        object.__setattr__(self, "_frame", (fwd, right, up_o))

    # ------------------------------------------------------------------ frame
    @property
    def perspective(self) -> bool:
        return self.projection == "perspective"

    @property
    def forward(self) -> np.ndarray:
        return self._frame[0].copy()

    @property
    def right(self) -> np.ndarray:
        return self._frame[1].copy()

    @property
    def up_vector(self) -> np.ndarray:
        return self._frame[2].copy()

    @property
    def width_px(self) -> int:
        return self.image_size[0]

    @property
    def height_px(self) -> int:
        return self.image_size[1]

    @property
    def eye(self) -> np.ndarray:
        return np.asarray(self.position_mm)

    def half_extent(self) -> tuple[float, float]:
        """Orthographic: half width/height of the image in mm.  Perspective: tan of half the FOV (x, y)."""
        w, h = self.image_size
        if self.perspective:
            ty = math.tan(math.radians(self.fov_deg) / 2.0)
            return ty * w / h, ty
        hw = self.width_mm / 2.0
        return hw, hw * h / w

    # ------------------------------------------------------------------ rays
    def rays(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Rays through continuous pixel coordinates ``(x, y)`` (pixel centres at +0.5).

        Returns origins and unit directions (``x.shape + (3,)``, float64, LPS mm).
        Orthographic rays start on the image plane through ``position_mm``;
        perspective rays start at the eye.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        w, h = self.image_size
        xn = 2.0 * x / w - 1.0
        yn = 1.0 - 2.0 * y / h
        fwd, right, up = self._frame
        ex, ey = self.half_extent()
        if self.perspective:
            d = fwd + (xn * ex)[..., None] * right + (yn * ey)[..., None] * up
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
            o = np.broadcast_to(self.eye, d.shape).copy()
        else:
            o = self.eye + (xn * ex)[..., None] * right + (yn * ey)[..., None] * up
            d = np.broadcast_to(fwd, o.shape).copy()
        return o, d

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Rays through every pixel centre, shape (height, width, 3) each."""
        w, h = self.image_size
        y, x = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
        return self.rays(x, y)

    def project(self, points_mm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous pixel coordinates ``(x, y)`` and depth (mm along ``forward``) of LPS points."""
        p = np.asarray(points_mm, dtype=np.float64)
        fwd, right, up = self._frame
        rel = p - self.eye
        depth = rows_dot(rel, fwd)
        ex, ey = self.half_extent()
        if self.perspective:
            with np.errstate(divide="ignore", invalid="ignore"):
                xn = rows_dot(rel, right) / (depth * ex)
                yn = rows_dot(rel, up) / (depth * ey)
        else:
            xn = rows_dot(rel, right) / ex
            yn = rows_dot(rel, up) / ey
        w, h = self.image_size
        return (xn + 1.0) * w / 2.0, (1.0 - yn) * h / 2.0, depth

    def pixel_size_mm(self, *, depth_mm: float | None = None) -> float:
        """Width of one pixel in mm (perspective: at ``depth_mm`` from the eye)."""
        ex, _ = self.half_extent()
        if self.perspective:
            if depth_mm is None:
                depth_mm = float(np.linalg.norm(np.subtract(self.look_at_mm, self.position_mm)))
            return 2.0 * ex * depth_mm / self.image_size[0]
        return 2.0 * ex / self.image_size[0]

    def to_dict(self) -> dict:
        return {"position_mm": list(self.position_mm), "look_at_mm": list(self.look_at_mm),
                "up": self.up_vector.tolist(), "projection": self.projection, "width_mm": self.width_mm,
                "fov_deg": self.fov_deg, "image_size": list(self.image_size)}


def view_direction(view: str | None = None, *, azimuth_deg: float = 0.0,
                   elevation_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(direction from target to camera, image up) for a named view or azimuth/elevation from AP."""
    if view is not None:
        key = str(view).lower()
        if key not in VIEWS:
            raise ValidationError(f"unknown view {view!r}; known: {', '.join(sorted(VIEWS))}")
        d, u = VIEWS[key]
        return np.asarray(d, dtype=np.float64), np.asarray(u, dtype=np.float64)
    az = math.radians(float(azimuth_deg))
    el = math.radians(float(elevation_deg))
    if not (math.isfinite(az) and math.isfinite(el)):
        raise ValidationError("azimuth and elevation must be finite")
    d = np.array([math.cos(el) * math.sin(az), -math.cos(el) * math.cos(az), math.sin(el)])
    # image up: superior, tilted back with the elevation (stays defined at +-90 degrees)
    up = np.array([-math.sin(el) * math.sin(az), math.sin(el) * math.cos(az), math.cos(el)])
    return d, up


def view_camera(volume: Volume, *, view: str | None = "ap", azimuth_deg: float | None = None,
                elevation_deg: float | None = None, perspective: bool = False, fov_deg: float = 30.0,
                size=512, zoom: float = 1.0, margin: float = 1.02, target_mm=None,
                distance_mm: float | None = None) -> Camera:
    """A camera that frames the whole volume from a standard direction.

    Parameters
    ----------
    view : one of :data:`VIEWS`, or None when azimuth/elevation are given.
    azimuth_deg, elevation_deg : degrees from the AP view (see module docstring).
    perspective, fov_deg : perspective projection with this vertical field of view.
    size : int or (width, height) in pixels.
    zoom : > 1 magnifies (narrower field).
    margin : extra room around the projected volume box (1.02 = 2 %).
    target_mm : look-at point (default the centre of the volume box).
    distance_mm : perspective eye distance from the target (default: the whole box fits).
    """
    if azimuth_deg is not None or elevation_deg is not None:
        d, up = view_direction(None, azimuth_deg=azimuth_deg or 0.0, elevation_deg=elevation_deg or 0.0)
    else:
        d, up = view_direction(view or "ap")
    if np.isscalar(size):
        size = (int(size), int(size))
    w, h = (int(s) for s in size)
    if not (np.isfinite(zoom) and zoom > 0):
        raise ValidationError(f"zoom must be positive, got {zoom}")
    # the voxel-edge box corners (the volume occupies [-0.5, n-0.5] in index space)
    n = np.asarray(volume.shape, dtype=np.float64)
    corners_idx = np.array([[a, b, c] for a in (-0.5, n[0] - 0.5) for b in (-0.5, n[1] - 0.5)
                            for c in (-0.5, n[2] - 0.5)])
    corners = volume.index_to_patient(corners_idx)
    centre = corners.mean(axis=0) if target_mm is None else np.asarray(target_mm, dtype=np.float64)
    fwd = -d / np.linalg.norm(d)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    up_o = np.cross(right, fwd)
    rel = corners - centre
    half_w = float(np.max(np.abs(rel @ right))) * margin
    half_h = float(np.max(np.abs(rel @ up_o))) * margin
    radius = float(np.max(np.linalg.norm(rel, axis=1)))
    aspect = w / h
    if not perspective:
        width_mm = 2.0 * max(half_w, half_h * aspect) / zoom
        pos = centre - fwd * (radius * 2.0 + 10.0)
        return Camera(position_mm=tuple(pos), look_at_mm=tuple(centre), up=tuple(up_o),
                      projection="orthographic", width_mm=width_mm, image_size=(w, h))
    fov = float(fov_deg)
    if not (0 < fov < 170):
        raise ValidationError(f"fov must be in (0, 170) degrees, got {fov}")
    if distance_mm is None:
        ty = math.tan(math.radians(fov) / 2.0)
        tx = ty * aspect
        # far enough that every corner projects inside the (zoomed) frame
        depth = rel @ fwd
        need = np.maximum(np.abs(rel @ right) * margin / (tx / zoom), np.abs(rel @ up_o) * margin / (ty / zoom))
        distance_mm = float(np.max(need - depth))
        distance_mm = max(distance_mm, radius * 1.05)
    pos = centre - fwd * float(distance_mm)
    return Camera(position_mm=tuple(pos), look_at_mm=tuple(centre), up=tuple(up_o), projection="perspective",
                  fov_deg=fov, image_size=(w, h))
