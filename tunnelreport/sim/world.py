"""Simulation configuration: one frozen dataclass holding every effective parameter of a run."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from tunnelreport.planner.base import Limits
from tunnelreport.sim.sensors import OdometryDrift

MISSIONS = ("explore", "goal-return")


@dataclass(frozen=True)
class SimConfig:
    """Everything a simulated flight depends on; recorded in the log's metadata.

    Rates in Hz, times in s, lengths in m. ``start_s`` is the take-off chainage, ``start_height_m``
    the hover height the flight starts from (above the floor at the centreline).
    """

    tunnel: str = "rome-sim"
    planner: str = "wall-following"
    mission: Literal["explore", "goal-return"] = "explore"
    d_sensed_m: float = 2.5
    duration_s: float = 60.0
    seed: int = 0
    images: bool = True
    image_scale: float = 0.25
    image_rate_hz: float = 15.0
    cameras: tuple[str, ...] = ("front", "left", "up", "right", "thermal")
    compressed_images: bool = True
    depth_width_px: int = 64
    depth_height_px: int = 48
    depth_rate_hz: float = 10.0
    odometry_rate_hz: float = 200.0
    range_rate_hz: float = 50.0
    mpc_rate_hz: float = 50.0
    planner_rate_hz: float = 10.0
    start_s: float = 2.0
    start_lateral_m: float = 0.0
    start_height_m: float = 1.0
    goal_distance_m: float = 25.0
    z_correction: str = "range"  # off | range (localization/): without it VIO z drift reaches metres in 1750 s
    map_matching: str = "on"  # on | off: x, y, yaw drift correction of each depth cloud against the onboard map
    planner_preset: str = "ours"  # tree planner parameters: presets/planner/<name>.toml or a TOML path
    initial_turn: bool = False  # a 360 deg turn after take-off so both walls are mapped early (paper's future work)
    body_radius_m: float = 0.45  # DJI Matrice 100: about 90 cm across
    limits: Limits = field(default_factory=Limits)
    drift: OdometryDrift = field(default_factory=OdometryDrift)
    voxel_size_m: float = 0.2  # Table 3
    # inspection rays per camera used to mark what was sensed; 0 = dense enough for every voxel of the footprint
    # at d_sensed (planner.gain.coverage_rays: 34 x 26 at 2.5 m)
    coverage_rays_x: int = 0
    coverage_rays_y: int = 0
    window_s: float = 1.0  # messages are produced and written in time-ordered windows of this length


@dataclass
class World:
    """The built world and onboard stack for one flight (see closed_loop.run_flight)."""

    tunnel: object
    rig: object
    defects: object
    planner: object
    controller: object
    vehicle: object
    vehicle_params: object
    render: object = None
    command_schedule: object = None
    onboard_map: object = None
    inspection_gain: object = None


def build_world(cfg: SimConfig, rig_name: str = "paper") -> World:
    """Tunnel, rig, defects, planner and MPC for ``cfg`` (heavy imports happen here)."""
    import math

    from tunnelreport.control import vehicle
    from tunnelreport.control.mpc import LinearMPC, MPCParams
    from tunnelreport.geometry.tunnel import Tunnel
    from tunnelreport.planner.base import make_planner
    from tunnelreport.rig import load_rig

    tunnel = Tunnel.from_preset(cfg.tunnel)
    rig = load_rig(rig_name)
    for name in cfg.cameras:
        rig.camera(name)  # unknown names raise BadInput
    vp = vehicle.VehicleParams()
    lim = cfg.limits
    import dataclasses

    mp = dataclasses.replace(MPCParams(), rate_hz=cfg.mpc_rate_hz, v_max_m_s=lim.v_max_m_s,
                             a_max_m_s2=lim.a_max_m_s2, yaw_rate_max_rad_s=lim.yaw_rate_max_rad_s)
    controller = LinearMPC(mp, vp)
    _, t0, _ = tunnel.centreline.frame(cfg.start_s)
    axis_yaw = math.atan2(t0[0, 1], t0[0, 0])
    extent = max(5.0, tunnel.length - cfg.start_s - 8.0)
    planner = make_planner(cfg.planner, d_sensed=cfg.d_sensed_m, limits=lim, extent_m=extent, axis_yaw=axis_yaw,
                           rig=rig, mission=cfg.mission, goal_distance_m=cfg.goal_distance_m, seed=cfg.seed,
                           tunnel=tunnel, initial_turn=cfg.initial_turn, planner_preset=cfg.planner_preset)
    from tunnelreport.mapping.voxel_map import MapParams, VoxelMap
    from tunnelreport.planner.gain import InspectionGain, coverage_rays, make_bundle

    onboard_map = VoxelMap(MapParams(voxel_size_m=cfg.voxel_size_m))
    # what the inspection cameras actually sensed, marked on the onboard map at every trigger, with rays dense
    # enough to hit every voxel of each footprint (planner.gain.coverage_rays); the replay resolves the same
    # count from the logged config
    nx, ny = coverage_rays(rig.visual, cfg.d_sensed_m, cfg.voxel_size_m, cfg.coverage_rays_x, cfg.coverage_rays_y)
    bundle = make_bundle(rig.visual, nx, ny, rig.inspection_near_m)
    gain = InspectionGain(bundle, cfg.d_sensed_m)
    from tunnelreport.sim.defects import place_defects

    defects = place_defects(tunnel, seed=cfg.seed)
    render = make_renderer(cfg, tunnel, defects) if cfg.images else None
    schedule = getattr(planner, "schedule", None)  # identification flights: open-loop commands
    return World(tunnel=tunnel, rig=rig, defects=defects, planner=planner, controller=controller,
                 vehicle=vehicle, vehicle_params=vp, render=render, command_schedule=schedule,
                 onboard_map=onboard_map, inspection_gain=gain)


def make_renderer(cfg: SimConfig, tunnel, defects):
    """``render(camera, T_map_from_optical, v_map, rng, stamp_ns) -> messages.Image`` for the closed loop."""
    import numpy as np

    from tunnelreport import messages as M
    from tunnelreport.sim.render import render_image, scene_for

    scene = scene_for(tunnel, defects)

    def render(cam, T_map_from_optical, v_map, rng, stamp_ns):
        img = render_image(tunnel, defects, cam, T_map_from_optical, cfg.image_scale, velocity_map=v_map,
                           rng=rng, scene=scene)
        enc = "mono16" if img.dtype == np.uint16 else "mono8"
        topic = f"/cameras/{cam.name}/image_raw" + ("/compressed" if cfg.compressed_images else "")
        return M.Image(stamp_ns, cam.name, enc, pixels=img, frame_id=f"{cam.name}_optical_frame", topic=topic)

    return render
