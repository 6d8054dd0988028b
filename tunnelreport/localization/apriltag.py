"""AprilTag (36h11) detection and pose with OpenCV: ``cv2.aruco.ArucoDetector`` + ``cv2.solvePnP``.

The tag frame follows Tunnel.tag_poses: x along the marker's image rows (row 0 at +x), y along its
columns (column 0 at +y), z = x cross y; the marker (black border included) spans ``size_m``. OpenCV
returns corners top-left, top-right, bottom-right, bottom-left of the marker image, i.e. tag-frame
points (+h, +h), (+h, -h), (-h, -h), (-h, +h).
"""

from __future__ import annotations

import numpy as np

from tunnelreport import messages as M


def _detector(relaxed: bool = False):
    import cv2

    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX  # sub-pixel corners for the pose
    if relaxed:
        # small, foreshortened floor tags (~3 px per cell): sample the upscaled cells more finely and
        # accept more bit errors (the z corrector gates detections against the surveyed tag positions)
        p.perspectiveRemovePixelPerCell = 10
        p.perspectiveRemoveIgnoredMarginPerCell = 0.25
        p.errorCorrectionRate = 1.0
        p.maxErroneousBitsInBorderRate = 0.6
    return cv2.aruco.ArucoDetector(d, p)


UPSCALE = 3


def tag_object_points(size_m: float) -> np.ndarray:
    h = size_m / 2
    return np.array([[h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0], [-h, h, 0.0]])


def detect_tags(image: np.ndarray, K: np.ndarray, size_m: float, stamp_ns: int = 0,
                frame_id: str = "depth_optical_frame", D: np.ndarray | None = None) -> list[M.AprilTagDetection]:
    """Detect 36h11 tags in a mono8 image; pose of each tag centre in the camera's optical frame."""
    import cv2

    from tunnelreport.geometry.se3 import matrix_to_quat_xyzw

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    corners, ids, _ = _detector().detectMarkers(img)
    out: list[M.AprilTagDetection] = []
    if ids is None or len(ids) == 0:
        # second pass on a 3x upscaled image (cubic) with relaxed bit sampling; corners scaled back
        up = UPSCALE
        big = cv2.resize(img, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC)
        corners, ids, _ = _detector(relaxed=True).detectMarkers(big)
        if ids is None or len(ids) == 0:
            return out
        # pixel centres: x_small = (x_big + 0.5) / up - 0.5
        corners = [(c + 0.5) / up - 0.5 for c in corners]
    h = size_m / 2
    # SOLVEPNP_IPPE_SQUARE wants (-h, h), (h, h), (h, -h), (-h, -h): our corners rotated by -90 deg about z
    obj = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    dist = np.zeros(5) if D is None else np.asarray(D, float)
    for c, i in zip(corners, ids.ravel(), strict=True):
        ok, rvec, tvec = cv2.solvePnP(obj, c.reshape(4, 2).astype(np.float64), np.asarray(K, float), dist,
                                      flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok:
            continue
        R_std, _ = cv2.Rodrigues(rvec)
        R = R_std @ Rz90  # camera_from_tag in the tag frame of Tunnel.tag_poses
        out.append(M.AprilTagDetection(int(stamp_ns), int(i), tvec.ravel().astype(float), matrix_to_quat_xyzw(R),
                                       float(size_m), frame_id))
    return out
