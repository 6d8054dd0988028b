"""``tunnelreport simulate``: a closed-loop flight in a procedural tunnel, written as an MCAP log."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

# goal-return flights end when the mission completes; this only caps one that never does
GOAL_RETURN_CAP_S = 900.0


def register(app: typer.Typer) -> None:
    app.command("simulate")(simulate)


def _parse_wxh(text: str) -> tuple[int, int]:
    from tunnelreport.errors import BadInput

    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise BadInput(f"--depth-resolution must look like 64x48, got '{text}'") from None
    if not (8 <= w <= 1280 and 6 <= h <= 960):
        raise BadInput(f"--depth-resolution {w}x{h} is outside 8x6 .. 1280x960")
    return w, h


def simulate(
    out: Annotated[Path, typer.Option("-o", "--out", help="Output flight log (.mcap). A summary is written "
                                      "beside it as FLIGHT.summary.json.")] = Path("flight.mcap"),
    tunnel: Annotated[str, typer.Option(help="Tunnel preset (rome-sim, italy-real) or a tunnel TOML file.")]
    = "rome-sim",
    planner: Annotated[str, typer.Option(help="Planner: wall-following, sysid (identification steps), or "
                                         "a later inspection planner.")] = "wall-following",
    mission: Annotated[str, typer.Option(help="explore (fly for --duration) or goal-return.")] = "explore",
    d_sensed: Annotated[float, typer.Option(help="Desired sensing distance d_sensed (m); wall following "
                                            "uses Table 4's distance and height for it.")] = 2.5,
    duration: Annotated[float | None, typer.Option(help="Simulated flight time (s); default 60 for explore, and "
                                                   "for goal-return a 900 s cap (the flight ends 2 s after the "
                                                   "mission completes).", min=0.1)] = None,
    seed: Annotated[int, typer.Option(help="Seed of every random draw (same seed, same log).")] = 0,
    images: Annotated[bool, typer.Option("--images/--no-images", help="Render the inspection cameras.")]
    = True,
    image_scale: Annotated[float, typer.Option(help="Image size as a fraction of full resolution (0, 1].")]
    = 0.25,
    image_rate: Annotated[float, typer.Option(help="Inspection trigger rate (Hz); the rig runs at 15.")]
    = 15.0,
    cameras: Annotated[str, typer.Option(help="Comma-separated cameras to render.")]
    = "front,left,up,right,thermal",
    depth_resolution: Annotated[str, typer.Option(help="Depth camera resolution WxH (64x48 matches the "
                                                  "0.2 m map at 6 m).")] = "64x48",
    max_speed: Annotated[float | None, typer.Option(help="Maximum speed (m/s). Default: the tunnel's \\[limits] "
                                                    "(italy-real: 0.5, the real test), else Table 3: 2.0.",
                                                    min=0.05)] = None,
    max_height: Annotated[float | None, typer.Option(help="Maximum flight height above the floor (m). Default: "
                                                     "the tunnel's \\[limits] (italy-real: 5.0, under the "
                                                     "catenary), else none.")] = None,
    safety_distance: Annotated[float | None, typer.Option(help="Collision radius / safety distance to obstacles "
                                                          "(m). Default: the tunnel's \\[limits] (italy-real: "
                                                          "1.5), else Table 3: 1.0.", min=0.3)] = None,
    mpc_rate: Annotated[float, typer.Option(help="MPC rate (Hz), 50-100.", min=10, max=200)] = 50.0,
    drift: Annotated[bool, typer.Option("--drift/--no-drift", help="Odometry drift (T265-like) on/off.")]
    = True,
    z_correction: Annotated[str, typer.Option(help="Online z correction: off, or range (downward rangefinder over "
                                              "flat floor; map -> odom on /tf).")] = "range",
    map_matching: Annotated[str, typer.Option(help="Online x, y and yaw drift correction: on (each depth cloud matched "
                                              "against the onboard map before it is integrated; map -> odom on "
                                              "/tf; the default) or off (the paper's stack).")] = "on",
    planner_config: Annotated[str, typer.Option(help="Tree planner parameters: a planner preset name (ours) or a "
                                                "TOML file with an \\[inspection] table (see "
                                                     "presets/planner/ours.toml).")] = "ours",
    initial_turn: Annotated[bool, typer.Option("--initial-turn", help="Tree planners: turn 360 deg after take-off "
                                               "so the depth camera maps both walls early.")] = False,
    goal_distance: Annotated[float, typer.Option(help="goal-return missions: the goal's distance ahead (m).")]
    = 25.0,
    raw_images: Annotated[bool, typer.Option("--raw-images", help="Write sensor_msgs/Image instead of "
                                             "CompressedImage (JPEG, PNG for thermal).")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Simulate a closed-loop inspection flight and write it as an MCAP log with ROS 2 messages."""
    import dataclasses
    import json

    from tunnelreport.commands._common import emit_summary, out_file, progress
    from tunnelreport.errors import BadInput
    from tunnelreport.planner.base import Limits

    out_file(out)
    from tunnelreport.sim.sensors import OdometryDrift
    from tunnelreport.sim.world import MISSIONS, SimConfig

    if mission not in MISSIONS:
        raise BadInput(f"unknown mission '{mission}'; valid missions: {', '.join(MISSIONS)}")
    if not 0 < image_scale <= 1:
        raise BadInput(f"--image-scale must be in (0, 1], got {image_scale}")
    if images and not 0 < image_rate <= 30:
        raise BadInput(f"--image-rate must be in (0, 30] Hz, got {image_rate}")
    if d_sensed <= 0:
        raise BadInput(f"--d-sensed must be positive, got {d_sensed}")
    from tunnelreport.localization.mapmatch import MAPMATCH_MODES

    if map_matching not in MAPMATCH_MODES:
        raise BadInput(f"--map-matching must be {' or '.join(MAPMATCH_MODES)}, got '{map_matching}'")
    if z_correction not in ("off", "range"):
        raise BadInput(f"--z-correction for simulate must be off or range, got '{z_correction}' (AprilTag "
                       "correction runs offline: replay --z-correction apriltag on a log with /apriltags)")
    from tunnelreport.geometry.tunnel import load_tunnel_spec

    if duration is None:
        duration = GOAL_RETURN_CAP_S if mission == "goal-return" else 60.0
    site = load_tunnel_spec(tunnel).limits
    max_speed = max_speed if max_speed is not None else (site.max_speed_m_s or 2.0)
    max_height = max_height if max_height is not None else (site.max_height_m or 100.0)
    safety_distance = safety_distance if safety_distance is not None else (site.safety_distance_m or 1.0)
    start_h = SimConfig.start_height_m
    if not max_height > start_h:
        raise BadInput(f"--max-height must be above the take-off height ({start_h:g} m), got {max_height:g}")
    if not (max_speed > 0 and safety_distance > 0):
        raise BadInput(f"--max-speed and --safety-distance must be > 0, got {max_speed:g} and {safety_distance:g}")
    from tunnelreport.planner.inspection import load_inspection_params

    load_inspection_params(planner_config)  # a bad file or key fails here, before the flight
    dw, dh = _parse_wxh(depth_resolution)
    cams = tuple(c.strip() for c in cameras.split(",") if c.strip())
    cfg = SimConfig(tunnel=tunnel, planner=planner, mission=mission, d_sensed_m=d_sensed,  # type: ignore[arg-type]
                    duration_s=duration, seed=seed, images=images, image_scale=image_scale,
                    image_rate_hz=image_rate, cameras=cams, compressed_images=not raw_images,
                    depth_width_px=dw, depth_height_px=dh, mpc_rate_hz=mpc_rate,
                    limits=Limits(v_max_m_s=max_speed, max_height_m=max_height, collision_radius_m=safety_distance,
                                  safety_distance_m=safety_distance),
                    drift=dataclasses.replace(OdometryDrift(), enabled=drift), initial_turn=initial_turn,
                    goal_distance_m=goal_distance, z_correction=z_correction, planner_preset=planner_config,
                    map_matching=map_matching)
    from tunnelreport.sim.run import simulate_to_log

    with progress() as bar:
        task = bar.add_task("simulating", total=duration)
        summary = simulate_to_log(cfg, out, on_progress=lambda t: bar.update(task, completed=t))
    emit_summary(summary, out.with_name(out.name.removesuffix(".mcap") + ".summary.json"), json_out)
    if not json_out:
        typer.echo(f"wrote {out} ({summary['file_bytes'] / 1e6:.1f} MB): {summary['duration_s']:.1f} s flown, "
                   f"{summary['path_length_m']:.1f} m, real-time factor {summary['real_time_factor']:.1f}x, "
                   f"{summary['collisions']} collision(s)")
    _ = json
