"""Typed internal messages: what the onboard stack consumes, whatever the source.

The simulator produces these and the log writer encodes them as standard ROS 2 messages; the log
readers decode ROS 1 / ROS 2 / MCAP messages back into them. Core code (mapping, planner, control)
never sees ROS types. Conventions (DESIGN.md section 3, REP 103/105):

- ``stamp_ns``: acquisition time (``header.stamp``) in integer nanoseconds.
- Quaternions are ``quat_xyzw`` (ROS order) at this boundary; positions in metres; SI units.
- Odometry: pose of ``child_frame_id`` (``base_link``) in ``frame_id`` (``odom``); twist in the
  child frame (ROS convention).
- Point clouds are in the sensor's optical frame (z forward, x right, y down).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CAMERA_NAMES = ("front", "left", "up", "right", "thermal")


def f32_decimal(x: float) -> float:
    """A float32 message field as the readers return it: the shortest decimal that rounds to the
    float32 (0.035, not 0.03500000014901161). The simulator uses it for what it logs as float32, so
    replaying the log computes with exactly the values the onboard stack used."""
    return float(str(np.float32(x)))  # (numpy's shortest round-trip repr; str skips repr's "np.float32(...)")


@dataclass(frozen=True, slots=True)
class Odometry:
    stamp_ns: int
    position: np.ndarray  # (3,) m, in frame_id
    quat_xyzw: np.ndarray  # (4,) orientation of child in frame_id
    linear_velocity: np.ndarray  # (3,) m/s, in child frame
    angular_velocity: np.ndarray  # (3,) rad/s, in child frame
    frame_id: str = "odom"
    child_frame_id: str = "base_link"
    topic: str = "/odometry"


@dataclass(frozen=True, slots=True)
class PointCloud:
    stamp_ns: int
    points: np.ndarray  # (N, 3) float32, metres, in frame_id (an optical frame)
    frame_id: str = "depth_optical_frame"
    topic: str = "/depth/points"


@dataclass(frozen=True, slots=True)
class Range:
    stamp_ns: int
    range_m: float  # +inf: no return (REP 117), -inf: too close
    min_range_m: float = 0.5
    max_range_m: float = 15.0
    field_of_view_rad: float = 0.035
    frame_id: str = "rangefinder_link"
    topic: str = "/range"


@dataclass(frozen=True, slots=True)
class CameraInfo:
    stamp_ns: int
    camera: str
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    D: np.ndarray = field(default_factory=lambda: np.zeros(5))
    distortion_model: str = "plumb_bob"
    frame_id: str = ""
    topic: str = ""


@dataclass(frozen=True, slots=True)
class Image:
    """An inspection image. Exactly one of ``pixels`` (decoded) or ``data`` (compressed) is set.

    Visual cameras: ``mono8`` or ``rgb8``; thermal: ``mono16`` in centi-kelvin.
    """

    stamp_ns: int
    camera: str
    encoding: str  # ROS encoding of the pixels: mono8, rgb8, bgr8, mono16
    pixels: np.ndarray | None = None  # (H, W) or (H, W, 3)
    data: bytes | None = None  # compressed bytes
    format: str = ""  # compressed format: "jpeg" or "png"
    frame_id: str = ""
    topic: str = ""


@dataclass(frozen=True, slots=True)
class Transform:
    stamp_ns: int
    parent: str
    child: str
    translation: np.ndarray  # (3,) child origin in parent
    quat_xyzw: np.ndarray  # (4,) child orientation in parent


@dataclass(frozen=True, slots=True)
class TFMessage:
    transforms: tuple[Transform, ...]
    static: bool
    topic: str = "/tf"


@dataclass(frozen=True, slots=True)
class AprilTagDetection:
    stamp_ns: int
    tag_id: int
    position: np.ndarray  # (3,) tag centre in frame_id
    quat_xyzw: np.ndarray  # (4,)
    size_m: float
    frame_id: str = "front_optical_frame"
    topic: str = "/apriltags"


@dataclass(frozen=True, slots=True)
class AttitudeCommand:
    """The MPC output sent to the inner (DJI N1-like) loop: roll, pitch, yaw rate, vertical velocity.

    Logged as ``tunnelreport_msgs/msg/AttitudeCommand`` on ``/control/command``.
    """

    stamp_ns: int
    roll_rad: float
    pitch_rad: float
    yaw_rate_rad_s: float
    vertical_velocity_m_s: float
    topic: str = "/control/command"


@dataclass(frozen=True, slots=True)
class Reference:
    """A position/velocity/yaw reference for the MPC (logged as nav_msgs/Odometry on /control/reference)."""

    stamp_ns: int
    position: np.ndarray  # (3,) in frame_id
    velocity: np.ndarray  # (3,) in frame_id
    yaw_rad: float
    topic: str = "/control/reference"
    frame_id: str = "odom"  # "map" when the onboard stack corrects the odometry (map -> odom on /tf)


@dataclass(frozen=True, slots=True)
class PlannerGoal:
    """The planner's chosen next waypoint (geometry_msgs/PoseStamped on /planner/goal)."""

    stamp_ns: int
    position: np.ndarray  # (3,) in frame_id
    yaw_rad: float
    gain: float = 0.0
    cost: float = 0.0
    topic: str = "/planner/goal"
    frame_id: str = "odom"  # "map" when the onboard stack corrects the odometry (map -> odom on /tf)


@dataclass(frozen=True, slots=True)
class OdometryBatch:
    """Consecutive :class:`Odometry` messages of one topic as arrays (what ``FlightLog.messages(...,
    odometry_batches=True)`` yields for a run of fixed-layout records, decoded at once): ``stamp_ns`` (n,)
    int64, ``values`` (n, 13) float64 = position (3), quaternion xyzw (4), linear (3) and angular (3)
    velocity, all finite. ``message(i)`` is row i as an :class:`Odometry` (views of ``values``)."""

    stamp_ns: np.ndarray
    values: np.ndarray
    frame_id: str = "odom"
    child_frame_id: str = "base_link"
    topic: str = "/odometry"

    def __len__(self) -> int:
        return len(self.stamp_ns)

    def message(self, i: int) -> Odometry:
        a = self.values[i]
        return Odometry(int(self.stamp_ns[i]), a[0:3], a[3:7], a[7:10], a[10:13], self.frame_id,
                        self.child_frame_id, self.topic)


Message = (
    Odometry | PointCloud | Range | CameraInfo | Image | TFMessage | AprilTagDetection
    | AttitudeCommand | Reference | PlannerGoal | OdometryBatch
)
