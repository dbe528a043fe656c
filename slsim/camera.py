"""Geometric optics of the endoscope camera (OpenCV conventions, camera frame = world frame).

Camera frame: x right, y down, z forward (the optical axis), mm. Pixel coordinates (u, v) follow
OpenCV: the centre of pixel (i, j) is at (u, v) = (i, j), so the image spans u in [-0.5, W - 0.5].
Lens distortion is Brown-Conrady with OpenCV's coefficient order (k1, k2, p1, p2, k3): a point
with normalised coordinates (x, y) = (X/Z, Y/Z) is imaged at

    r^2 = x^2 + y^2,  s = 1 + k1 r^2 + k2 r^4 + k3 r^6
    x_d = x s + 2 p1 x y + p2 (r^2 + 2 x^2),  y_d = y s + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy

Vignetting (relative illumination at the sensor) is the natural cos^4 law of the chief ray angle
times an optional even polynomial 1 + v2 r_d^2 + v4 r_d^4 in normalised distorted radius.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path

import numpy as np

from slio.errors import InputError
from slio.validate import ConfigError, check_finite_fields, check_keys, read_toml
from slsim._camera_kernels import undistort_points

#: Named cameras: ``cameras/NAME.toml`` with [provenance], [geometry] (this module) and [sensor] tables.
CAMERAS_DIR = Path(__file__).resolve().parents[1] / "cameras"

UNDISTORT_ITERATIONS = 30  # fixed-point iterations of the inverse; converges to ~1e-12 for |k1| < 0.5


@dataclass(frozen=True)
class CameraConfig:
    """Sensor geometry and lens of the SL camera. Defaults: the paper's CCD behind a rigid endoscope."""

    width_px: int = 1024              # (paper) Sony ICX204AK class CCD, 1024 x 768
    height_px: int = 768
    pixel_pitch_um: float = 4.65      # (paper sensor) 4.65 um square pixels
    hfov_deg: float = 60.0            # modelled: rigid endoscope optics, horizontal field of view
    principal_offset_px: tuple[float, float] = (0.0, 0.0)  # principal point minus image centre
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)  # k1 k2 p1 p2 k3
    vignetting_cos4: bool = True      # natural cos^4 fall-off of illumination (thin-lens law)
    vignetting_poly: tuple[float, float] = (0.0, 0.0)  # v2, v4: extra (mechanical) vignetting

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 8:
                raise ConfigError(f"camera.{name}: expected an integer >= 8, got {value!r}")
        if not self.pixel_pitch_um > 0:
            raise ConfigError(f"camera.pixel_pitch_um: expected a positive number, got {self.pixel_pitch_um}")
        if not 1.0 <= self.hfov_deg <= 170.0:
            raise ConfigError(f"camera.hfov_deg: expected 1..170 degrees, got {self.hfov_deg}")
        for name, length in (("principal_offset_px", 2), ("distortion", 5), ("vignetting_poly", 2)):
            value = getattr(self, name)
            if len(value) != length:
                raise ConfigError(f"camera.{name}: expected {length} numbers, got {value!r}")
            object.__setattr__(self, name, tuple(float(v) for v in value))
        check_finite_fields(self, "camera")

    @property
    def focal_px(self) -> float:
        """Focal length in pixels (square pixels): (W / 2) / tan(hfov / 2)."""
        return 0.5 * self.width_px / np.tan(np.radians(self.hfov_deg) / 2)

    @property
    def focal_mm(self) -> float:
        return self.focal_px * self.pixel_pitch_um * 1e-3

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix, OpenCV pixel convention."""
        cx = 0.5 * self.width_px - 0.5 + self.principal_offset_px[0]
        cy = 0.5 * self.height_px - 0.5 + self.principal_offset_px[1]
        return np.array([[self.focal_px, 0.0, cx], [0.0, self.focal_px, cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(self.distortion)

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) normalised undistorted coordinates -> (N, 2) normalised distorted coordinates."""
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        s = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        return np.column_stack([x * s + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                                y * s + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y])

    def undistort(self, xy_d: np.ndarray) -> np.ndarray:
        """(N, 2) normalised distorted -> undistorted coordinates (fixed-point inverse, as OpenCV)."""
        if not self.has_distortion:
            return np.array(xy_d, dtype=np.float64)
        xy_d = np.asarray(xy_d, dtype=np.float64)
        x, y = undistort_points(np.ascontiguousarray(xy_d[:, 0]), np.ascontiguousarray(xy_d[:, 1]), *self.distortion,
                                UNDISTORT_ITERATIONS)  # compiled: the numpy loop took 0.7 s for a 1024 x 768 frame
        return np.column_stack([x, y])

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) pixel coordinates (u, v); NaN behind the camera."""
        p = np.asarray(points_mm, dtype=np.float64)
        z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
        xy_d = self.distort(p[:, :2] / z[:, None])
        K = self.K
        return np.column_stack([K[0, 0] * xy_d[:, 0] + K[0, 2], K[1, 1] * xy_d[:, 1] + K[1, 2]])

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates -> (N, 3) unit ray directions in the camera frame."""
        K = self.K
        xy_d = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]])
        xy = self.undistort(xy_d)
        d = np.column_stack([xy, np.ones(len(uv))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def pixel_centre_rays(self) -> np.ndarray:
        """(H * W, 3) unit rays through every pixel centre, row by row (``pixel_rays`` of the grid);
        read-only, computed once per camera (the truth and the vignetting both need them)."""
        return _pixel_centre_rays(self)

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) bool: inside the sensor area."""
        return ((uv[:, 0] >= -0.5) & (uv[:, 0] < self.width_px - 0.5)
                & (uv[:, 1] >= -0.5) & (uv[:, 1] < self.height_px - 0.5))

    def relative_illumination(self) -> np.ndarray:
        """(H, W) float32 vignetting factor at each pixel centre (1 on the optical axis); read-only, cached."""
        return _relative_illumination(self)

    def to_dict(self) -> dict:
        d = asdict(self)
        for name in ("principal_offset_px", "distortion", "vignetting_poly"):
            d[name] = list(getattr(self, name))
        return d


def _pixel_grid(camera: CameraConfig) -> np.ndarray:
    """(H * W, 2) float64 (u, v) of every pixel centre, row by row."""
    v, u = np.mgrid[0:camera.height_px, 0:camera.width_px]
    return np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)


@lru_cache(maxsize=2)
def _pixel_centre_rays(camera: CameraConfig) -> np.ndarray:
    rays = camera.pixel_rays(_pixel_grid(camera))
    rays.flags.writeable = False
    return rays


@lru_cache(maxsize=8)
def _relative_illumination(camera: CameraConfig) -> np.ndarray:
    uv = _pixel_grid(camera)
    factor = np.ones(len(uv))
    if camera.vignetting_cos4:
        factor *= camera.pixel_centre_rays()[:, 2] ** 4
    v2, v4 = camera.vignetting_poly
    if v2 or v4:
        K = camera.K
        r2 = ((uv[:, 0] - K[0, 2]) / K[0, 0]) ** 2 + ((uv[:, 1] - K[1, 2]) / K[1, 1]) ** 2
        factor *= 1.0 + r2 * (v2 + r2 * v4)
    factor = factor.reshape(camera.height_px, camera.width_px).astype(np.float32)
    factor.flags.writeable = False
    return factor


def camera_file(spec: str) -> Path:
    """A named camera ("icx204_endoscope" -> cameras/icx204_endoscope.toml) or a path to a .toml file."""
    path = Path(spec) if spec.endswith(".toml") else CAMERAS_DIR / f"{spec}.toml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in CAMERAS_DIR.glob("*.toml")))
        raise ConfigError(f"{path}: camera file not found (named cameras: {known})")
    return path


def read_camera_table(spec: str, table: str) -> tuple[Path, dict]:
    """(file, its ``[table]``) of a camera file; ConfigError naming the file when absent or invalid."""
    path = camera_file(spec)
    data = read_toml(path, what="camera file")
    if table not in data:
        raise ConfigError(f"{path}: {table}: required table is missing")
    return path, data[table]


def load_camera_geometry(spec: str, **overrides) -> CameraConfig:
    """CameraConfig from the ``[geometry]`` table of a camera file; ``overrides`` replace fields."""
    path, table = read_camera_table(spec, "geometry")
    names = [f.name for f in fields(CameraConfig)]
    check_keys(table, source=str(path), section="geometry", required=(), optional=names)
    try:
        return CameraConfig(**{**table, **overrides})
    except InputError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
