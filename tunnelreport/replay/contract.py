"""The flight-log topic contract (DESIGN.md section 3): topic names, ROS 2 types, custom message
definitions, the typestore that knows them, and the ``--topics`` remapping file.

Everything here is pure data except :func:`load_topic_map` (reads a TOML file) and
:func:`typestore` (builds a rosbags typestore once and caches it).
"""

from __future__ import annotations

import functools
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING

from tunnelreport.errors import BadInput
from tunnelreport.messages import CAMERA_NAMES

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

# --- topic names -------------------------------------------------------------------------------
ODOMETRY = "/odometry"
GROUND_TRUTH_ODOMETRY = "/ground_truth/odometry"
DEPTH_POINTS = "/depth/points"
RANGE = "/range"
APRILTAGS = "/apriltags"
PLANNER_GOAL = "/planner/goal"
CONTROL_REFERENCE = "/control/reference"
CONTROL_COMMAND = "/control/command"
TF = "/tf"
TF_STATIC = "/tf_static"


def camera_image_topic(camera: str, compressed: bool) -> str:
    """``/cameras/<camera>/image_raw`` or ``.../image_raw/compressed``."""
    return f"/cameras/{camera}/image_raw" + ("/compressed" if compressed else "")


def camera_info_topic(camera: str) -> str:
    return f"/cameras/{camera}/camera_info"


def camera_from_topic(topic: str) -> str | None:
    """The camera name of a ``/cameras/<name>/...`` topic, else None."""
    parts = topic.split("/")
    if len(parts) >= 3 and parts[0] == "" and parts[1] == "cameras" and parts[2]:
        return parts[2]
    return None


def optical_frame(camera: str) -> str:
    """REP 103 optical frame of a camera (z forward, x right, y down)."""
    return f"{camera}_optical_frame"


# --- ROS 2 type names --------------------------------------------------------------------------
T_ODOMETRY = "nav_msgs/msg/Odometry"
T_POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
T_RANGE = "sensor_msgs/msg/Range"
T_IMAGE = "sensor_msgs/msg/Image"
T_COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
T_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
T_TF = "tf2_msgs/msg/TFMessage"
T_TF_ROS1 = "tf/msg/tfMessage"  # pre-tf2 ROS 1 bags
T_POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
T_ATTITUDE_COMMAND = "tunnelreport_msgs/msg/AttitudeCommand"
T_APRILTAG = "tunnelreport_msgs/msg/AprilTagDetection"
T_APRILTAG_ARRAY = "tunnelreport_msgs/msg/AprilTagDetectionArray"

# The contract: topic -> ROS 2 type (cameras expanded). Images may be raw or compressed.
CONTRACT_TOPICS: dict[str, str] = {
    ODOMETRY: T_ODOMETRY,
    GROUND_TRUTH_ODOMETRY: T_ODOMETRY,
    DEPTH_POINTS: T_POINTCLOUD2,
    RANGE: T_RANGE,
    APRILTAGS: T_APRILTAG_ARRAY,
    PLANNER_GOAL: T_POSE_STAMPED,
    CONTROL_REFERENCE: T_ODOMETRY,
    CONTROL_COMMAND: T_ATTITUDE_COMMAND,
    TF: T_TF,
    TF_STATIC: T_TF,
    **{camera_info_topic(c): T_CAMERA_INFO for c in CAMERA_NAMES},
}

# Custom message definitions (ROS 2 .msg syntax), registered with rosbags' get_types_from_msg.
CUSTOM_MSGDEFS: dict[str, str] = {
    T_ATTITUDE_COMMAND: (
        "# MPC output for the inner attitude loop (DJI N1-like): roll, pitch, yaw rate, climb rate.\n"
        "std_msgs/Header header\n"
        "float64 roll\n"
        "float64 pitch\n"
        "float64 yaw_rate\n"
        "float64 vertical_velocity\n"
    ),
    T_APRILTAG: "int32 id\nfloat64 size\ngeometry_msgs/Pose pose\n",
    T_APRILTAG_ARRAY: "std_msgs/Header header\ntunnelreport_msgs/AprilTagDetection[] detections\n",
}

# Range.radiation_type: 0 ULTRASOUND, 1 INFRARED; no LIDAR constant up to Kilted, so lasers use 1.
RADIATION_INFRARED = 1
# PointCloud2 PointField.datatype constants (sensor_msgs/PointField).
POINTFIELD_FLOAT32 = 7
POINTFIELD_FLOAT64 = 8

# rosbag2 QoS for latched /tf_static (TRANSIENT_LOCAL durability), as rosbag2 writes it into MCAP
# channel metadata "offered_qos_profiles", so `ros2 bag play` re-latches the mounts.
TF_STATIC_QOS_YAML = (
    "- history: 1\n  depth: 1\n  reliability: 1\n  durability: 1\n"
    "  deadline:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  lifespan:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 2147483647\n    nsec: 4294967295\n"
    "  avoid_ros_namespace_conventions: false\n"
)


def custom_types() -> dict:
    """Field definitions of the custom types, in rosbags' ``Typesdict`` form."""
    from rosbags.typesys import get_types_from_msg

    types: dict = {}
    for name, text in CUSTOM_MSGDEFS.items():
        types.update(get_types_from_msg(text, name))
    return types


@functools.cache
def typestore() -> Typestore:
    """ROS 2 Humble typestore with the project's custom types registered (cached, do not mutate)."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(custom_types())
    return ts


@functools.cache
def msgdef(msgtype: str) -> str:
    """Concatenated ROS 2 message definition (``ros2msg`` schema text) of ``msgtype``."""
    text, _ = typestore().generate_msgdef(msgtype, ros_version=2)
    return text


def load_topic_map(path: str | Path) -> dict[str, str]:
    """Read a ``--topics`` remapping file: ``[topics]`` table of ``"/file/topic" = "/contract/topic"``.

    Returns ``{file_topic: contract_topic}``. Raises :class:`BadInput` naming the file and the bad
    entry when the file is missing, is not TOML, or maps a name that is not an absolute topic.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BadInput(f"topic map {path}: file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BadInput(f"topic map {path}: cannot read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise BadInput(f"topic map {path}: not valid TOML: {e}") from None
    table = data.get("topics")
    unknown = set(data) - {"topics"}
    if unknown:
        raise BadInput(f"topic map {path}: unknown table(s) {sorted(unknown)}; expected only [topics]")
    if not isinstance(table, dict):
        raise BadInput(f'topic map {path}: needs a [topics] table of "/file/topic" = "/contract/topic"')
    out: dict[str, str] = {}
    targets: dict[str, str] = {}
    for src, dst in table.items():
        if not isinstance(dst, str):
            raise BadInput(f"topic map {path}: [topics] {src!r} must map to a string, got {dst!r}")
        for name in (src, dst):
            if not name.startswith("/") or any(ch.isspace() for ch in name):
                raise BadInput(f"topic map {path}: {name!r} is not an absolute topic name")
        if dst in targets:
            raise BadInput(f"topic map {path}: {src!r} and {targets[dst]!r} both map to {dst!r}")
        targets[dst] = src
        out[src] = dst
    return out
