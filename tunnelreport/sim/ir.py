"""The forward depth camera's infrared view (Orbbec Astra class: 640x480 IR, here 320x240 by default).

Structured-light depth cameras expose their IR image; floor AprilTags printed in IR-visible ink show in
it (the paper detects them for z correction). We render it with the visual renderer (sim/render.py:
lining texture, AprilTag plates as Region.TAG, LED falloff, sensor noise) through a pinhole camera with
the depth camera's field of view and mount.
"""

from __future__ import annotations

import math

import numpy as np

from tunnelreport.rig import CameraSpec, DepthSpec, Mount

IR_WIDTH_PX = 320
IR_HEIGHT_PX = 240


def ir_camera_spec(depth: DepthSpec, width_px: int = IR_WIDTH_PX, height_px: int = IR_HEIGHT_PX,
                   mount: Mount | None = None) -> CameraSpec:
    """A CameraSpec with the depth camera's FOV and mount (focal length 1 mm, sensor sized to the FOV).

    ``mount`` overrides the depth camera's mount (e.g. pitched down so that floor tags are seen at
    more than ~45 deg elevation: level-mounted, the 49.5 deg vertical FOV sees the floor only below
    25 deg, where a 0.4 m 36h11 tag spans ~2 px per cell at 320x240 and does not decode)."""
    f_mm = 1.0
    sw = 2.0 * f_mm * math.tan(math.radians(depth.hfov_deg) / 2)
    sh = 2.0 * f_mm * math.tan(math.radians(depth.vfov_deg) / 2)
    return CameraSpec(name="depth_ir", model="depth camera IR", sensor_width_mm=sw, sensor_height_mm=sh,
                      width_px=width_px, height_px=height_px, focal_length_mm=f_mm, mount=mount or depth.mount)


def render_ir(tunnel, depth: DepthSpec, T_map_from_base: np.ndarray, rng: np.random.Generator | None = None,
              width_px: int = IR_WIDTH_PX, height_px: int = IR_HEIGHT_PX, scene=None, mount: Mount | None = None,
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render the IR image of the depth camera for a body pose (4, 4).

    Returns (image (H, W) uint8, K (3, 3), T_map_from_optical (4, 4) of the IR camera).
    """
    from tunnelreport.sim.render import render_image

    cam = ir_camera_spec(depth, width_px, height_px, mount)
    T_opt = np.asarray(T_map_from_base, float) @ cam.mount.T_base_from_optical()
    img = render_image(tunnel, None, cam, T_opt, 1.0, rng=rng, scene=scene)
    return img, cam.K(1.0), T_opt
