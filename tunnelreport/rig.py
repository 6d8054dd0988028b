"""The sensor rig: inspection cameras (paper's Table 1), depth camera and rangefinder, with mounts.

Intrinsics are derived from the datasheet values the paper gives (sensor size, focal length,
resolution): ``fx = f * I_w / S_w`` px, principal point at the image centre. Mounts are given as
the camera *link* pose in ``base_link`` (FLU), as translation and roll/pitch/yaw; the optical frame
is the link rotated by REP 103's optical convention (:data:`geometry.se3.R_LINK_FROM_OPTICAL`).
A pitch of -10 deg tilts a forward or sideways camera 10 deg upward (ROS: positive pitch noses down).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tunnelreport.config import load_dataclass, read_toml
from tunnelreport.geometry.se3 import R_LINK_FROM_OPTICAL, rpy_to_matrix


@dataclass(frozen=True)
class Mount:
    """Pose of a sensor link in base_link: translation (m) and ROS roll/pitch/yaw (deg)."""

    xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def R_base_from_link(self) -> np.ndarray:
        r, p, y = (math.radians(v) for v in self.rpy_deg)
        return rpy_to_matrix(r, p, y)

    def T_base_from_optical(self) -> np.ndarray:
        """4x4 pose of the optical frame (z forward, x right, y down) in base_link."""
        T = np.eye(4)
        T[:3, :3] = self.R_base_from_link() @ R_LINK_FROM_OPTICAL
        T[:3, 3] = self.xyz_m
        return T


@dataclass(frozen=True)
class CameraSpec:
    """One inspection camera (paper's Table 1)."""

    name: str
    model: str
    sensor_width_mm: float  # S_w
    sensor_height_mm: float
    width_px: int  # I_w
    height_px: int
    focal_length_mm: float  # f
    mount: Mount = field(default_factory=Mount)
    thermal: bool = False
    weight_g: float = 0.0

    @property
    def pixel_pitch_mm(self) -> float:
        return self.sensor_width_mm / self.width_px

    @property
    def fx_px(self) -> float:
        return self.focal_length_mm * self.width_px / self.sensor_width_mm

    @property
    def fy_px(self) -> float:
        return self.focal_length_mm * self.height_px / self.sensor_height_mm

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2 * math.atan(self.sensor_width_mm / 2 / self.focal_length_mm))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2 * math.atan(self.sensor_height_mm / 2 / self.focal_length_mm))

    def K(self, scale: float = 1.0) -> np.ndarray:
        """3x3 intrinsics for the image scaled by ``scale`` (pixel-centre convention of OpenCV/ROS)."""
        w, h = self.scaled_size(scale)
        sx, sy = w / self.width_px, h / self.height_px
        return np.array(
            [[self.fx_px * sx, 0.0, w / 2 - 0.5], [0.0, self.fy_px * sy, h / 2 - 0.5], [0.0, 0.0, 1.0]]
        )

    def scaled_size(self, scale: float) -> tuple[int, int]:
        return max(1, round(self.width_px * scale)), max(1, round(self.height_px * scale))


@dataclass(frozen=True)
class DepthSpec:
    """Depth camera (Orbbec Astra in the paper; the simulation's 60 x 49.5 deg, 6 m)."""

    hfov_deg: float = 60.0
    vfov_deg: float = 49.5
    max_range_m: float = 6.0
    min_range_m: float = 0.4
    width_px: int = 64
    height_px: int = 48
    rate_hz: float = 10.0
    # Structured-light depth noise sigma_z = a * z^2 (Khoshelham & Elberink 2012 for the Kinect-class
    # sensors, a ~ 1.4e-3..2.85e-3 /m); Astra is of the same class. Use 2.0e-3 /m.
    noise_a_per_m: float = 2.0e-3
    far_clip_m: float = 10.0  # no-return pixels are published at this depth (> max_range: free space only)
    mount: Mount = field(default_factory=lambda: Mount((0.15, 0.0, 0.05), (0.0, 0.0, 0.0)))

    def K(self) -> np.ndarray:
        fx = self.width_px / 2 / math.tan(math.radians(self.hfov_deg) / 2)
        fy = self.height_px / 2 / math.tan(math.radians(self.vfov_deg) / 2)
        return np.array([[fx, 0, self.width_px / 2 - 0.5], [0, fy, self.height_px / 2 - 0.5], [0, 0, 1.0]])


@dataclass(frozen=True)
class RangefinderSpec:
    """Downward TeraRanger Evo (up to 15 m)."""

    max_range_m: float = 15.0
    min_range_m: float = 0.5
    rate_hz: float = 50.0
    noise_sigma_m: float = 0.02  # Evo 15 m datasheet: +-4 cm accuracy over range; 1 sigma ~2 cm
    field_of_view_rad: float = 0.035  # 2 deg
    mount: Mount = field(default_factory=lambda: Mount((0.0, 0.0, -0.1), (0.0, 90.0, 0.0)))


@dataclass(frozen=True)
class Rig:
    cameras: tuple[CameraSpec, ...]
    depth: DepthSpec = field(default_factory=DepthSpec)
    rangefinder: RangefinderSpec = field(default_factory=RangefinderSpec)
    trigger_rate_hz: float = 15.0  # hardware-synchronised triggers (paper section 2)
    # Inspection rays count no hit nearer than this (m) from a camera centre. The cameras sit inside the
    # airframe (the vehicle's body radius is 0.45 m, DJI Matrice 100): lining that close would be a
    # collision, so a mapped voxel there is a map artefact. Drifting odometry puts them there: a wall
    # mapped on an earlier pass lands where the drone flies later, and a camera centre inside it would
    # "sense" it at 0 m (measured on wall-following flights: 5 % of observed voxels; docs/metrics.md).
    inspection_near_m: float = 0.3

    def camera(self, name: str) -> CameraSpec:
        for c in self.cameras:
            if c.name == name:
                return c
        from tunnelreport.errors import BadInput

        raise BadInput(f"unknown camera '{name}'; the rig has: {', '.join(c.name for c in self.cameras)}")

    @property
    def visual(self) -> tuple[CameraSpec, ...]:
        return tuple(c for c in self.cameras if not c.thermal)


def load_rig(name_or_path: str | Path = "paper") -> Rig:
    """Load a rig preset (``paper``) or a user TOML file of the same schema."""
    data, where = read_toml(name_or_path, "rig")
    return load_dataclass(Rig, data, where)
