"""Pinhole geometry of the endoscope camera (OpenCV conventions, camera frame = world frame).

Camera frame: x right, y down, z forward (the optical axis), mm. Pixel coordinates (u, v) follow
OpenCV: the centre of pixel (i, j) is at (u, v) = (i, j), so the image spans u in [-0.5, W - 0.5].
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from slsim.config import ConfigError


@dataclass(frozen=True)
class CameraConfig:
    """Sensor and lens of the SL camera. Defaults: the paper's CCD behind a rigid endoscope."""

    width_px: int = 1024              # (paper) Sony ICX204AK class CCD, 1024 x 768
    height_px: int = 768
    pixel_pitch_um: float = 4.65      # (paper sensor) 4.65 um square pixels
    hfov_deg: float = 60.0            # modelled: rigid endoscope optics, horizontal field of view
    principal_offset_px: tuple[float, float] = (0.0, 0.0)  # principal point minus image centre

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 8:
                raise ConfigError(f"camera.{name}: expected an integer >= 8, got {value!r}")
        if not self.pixel_pitch_um > 0:
            raise ConfigError(f"camera.pixel_pitch_um: expected a positive number, got {self.pixel_pitch_um}")
        if not 1.0 <= self.hfov_deg <= 170.0:
            raise ConfigError(f"camera.hfov_deg: expected 1..170 degrees, got {self.hfov_deg}")
        object.__setattr__(self, "principal_offset_px", tuple(float(v) for v in self.principal_offset_px))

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

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) pixel coordinates (u, v); NaN behind the camera."""
        p = np.asarray(points_mm, dtype=np.float64)
        z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
        K = self.K
        return np.column_stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]])

    def pixel_rays(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates -> (N, 3) unit ray directions in the camera frame."""
        K = self.K
        d = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1],
                             np.ones(len(uv))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) bool: inside the sensor area."""
        return ((uv[:, 0] >= -0.5) & (uv[:, 0] < self.width_px - 0.5)
                & (uv[:, 1] >= -0.5) & (uv[:, 1] < self.height_px - 0.5))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["principal_offset_px"] = list(self.principal_offset_px)
        return d
