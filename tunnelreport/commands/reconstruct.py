"""``tunnelreport reconstruct``: pycolmap model, point cloud, corrected trajectory and accuracy of a flight."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    app.command("reconstruct")(reconstruct)


def reconstruct(
    flight: Annotated[Path, typer.Argument(help="Flight log (.mcap, ROS 1 .bag or ROS 2 bag folder).")],
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder (re-running resumes in it).")]
    = Path("reconstruction"),
    cameras: Annotated[str, typer.Option(help="Comma-separated cameras to reconstruct from; empty: every "
                                         "visual camera in the log.")] = "",
    mode: Annotated[str, typer.Option(help="poses: triangulate with the logged poses held fixed (fast); "
                                      "sfm: rig-aware SfM aligned to the logged trajectory (drift removal).")]
    = "sfm",
    min_spacing: Annotated[float, typer.Option(help="Keep a trigger once the drone moved this far (m).",
                                               min=0.0)] = 0.3,
    max_frames: Annotated[int, typer.Option(help="At most this many frames (0: all).", min=0)] = 0,
    max_features: Annotated[int, typer.Option(help="SIFT features per image.", min=64)] = 4096,
    max_image_size: Annotated[int, typer.Option(help="Images are downscaled to this size for SIFT (px).",
                                                min=64)] = 1600,
    overlap: Annotated[int, typer.Option(help="Sequential pairs: next N frames of the same camera.", min=1)] = 4,
    spatial_neighbors: Annotated[int, typer.Option(help="Spatial pairs per image from the logged poses "
                                                   "(0: none).", min=0)] = 6,
    rig_verification: Annotated[bool, typer.Option("--rig-verification/--no-rig-verification",
                                                   help="COLMAP's rig verification of frame pairs (slow).")]
    = False,
    mapper: Annotated[str, typer.Option(help="sfm mapper: global (GLOMAP; the rig fixes the metric scale) or "
                                        "incremental.")] = "global",
    pose_source: Annotated[str, typer.Option(help="poses mode: odometry or ground_truth (simulated flights).")]
    = "odometry",
    register: Annotated[str, typer.Option(help="sfm: what anchors the model after the trajectory alignment: "
                                          "odometry (the logged trajectory only) or tunnel (also a similarity "
                                          "ICP of the points onto the tunnel's design surface).")] = "odometry",
    tunnel: Annotated[str | None, typer.Option(help="--register tunnel: tunnel preset or TOML (default: the "
                                               "log's tunnel_spec.json).")] = None,
    depth_scale: Annotated[bool, typer.Option("--depth-scale/--no-depth-scale", help="sfm: take the model's "
                                              "metric scale from the depth camera's ranges (drift-free; used "
                                              "when the log has depth clouds) instead of the rig's lever arms or "
                                              "the odometry.")] = True,
    threads: Annotated[int, typer.Option(help="pycolmap threads.", min=1)] = 2,
    colmap_log: Annotated[bool, typer.Option("--colmap-log/--no-colmap-log",
                                             help="Show COLMAP's own progress log (info level) on stderr; by "
                                                  "default only its warnings and errors.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Reconstruct the lining from a flight's images with pycolmap: COLMAP model, PLY, TUM trajectory, summary."""
    import dataclasses

    from tunnelreport.commands._common import emit_summary, out_dir, progress
    from tunnelreport.errors import BadInput
    from tunnelreport.photogrammetry.colmap import FeatureOptions, MapperOptions, MatchOptions
    from tunnelreport.photogrammetry.frames import FrameOptions
    from tunnelreport.photogrammetry.pipeline import AlignOptions, ReconstructOptions
    from tunnelreport.photogrammetry.pipeline import reconstruct as run

    out_dir(out)
    if mode not in ("poses", "sfm"):
        raise BadInput(f"--mode must be poses or sfm, got '{mode}'")
    if pose_source not in ("odometry", "ground_truth"):
        raise BadInput(f"--pose-source must be odometry or ground_truth, got '{pose_source}'")
    if register not in ("odometry", "tunnel"):
        raise BadInput(f"--register must be odometry or tunnel, got '{register}'")
    if tunnel is not None:
        from tunnelreport.geometry.tunnel import load_tunnel_spec

        load_tunnel_spec(tunnel)  # a bad preset or file fails before any work
    cams = tuple(c.strip() for c in cameras.split(",") if c.strip()) or None
    opts = ReconstructOptions(
        mode=mode,  # type: ignore[arg-type]
        frames=dataclasses.replace(FrameOptions(), cameras=cams, min_spacing_m=min_spacing,
                                   max_frames=max_frames or None),
        features=dataclasses.replace(FeatureOptions(), max_num_features=max_features, max_image_size=max_image_size,
                                     num_threads=threads),
        matching=dataclasses.replace(MatchOptions(), overlap=overlap, max_neighbors=spatial_neighbors,
                                     rig_verification=rig_verification, num_threads=threads),
        mapper=dataclasses.replace(MapperOptions(), mapper=mapper, num_threads=threads),
        pose_source=pose_source,  # type: ignore[arg-type]
        alignment=dataclasses.replace(AlignOptions(), register=register, tunnel=tunnel,
                                      depth_scale=depth_scale),  # type: ignore[arg-type]
    )
    import pycolmap

    pycolmap.logging.minloglevel = int(pycolmap.logging.INFO if colmap_log else pycolmap.logging.WARNING)
    stages = ("frames", "features", "matching", mode, "outputs")
    with progress() as bar:
        task = bar.add_task("reconstruct", total=len(stages))

        def on_stage(name: str, frac: float) -> None:
            i = stages.index(name) if name in stages else 0
            bar.update(task, completed=i + min(1.0, frac), description=name)

        summary = run(flight, out, opts, on_stage)
        bar.update(task, completed=len(stages), description="done")
    warning = (summary.get("alignment") or {}).get("warning")
    if warning:
        import sys

        print(f"tunnelreport: warning: {flight}: {warning}", file=sys.stderr)
    emit_summary(summary, None, json_out)
    if not json_out:
        msg = (f"wrote {out}: {summary['registered_frames']}/{summary['frames']} frames registered, "
               f"{summary['points']} points, reprojection {summary['mean_reprojection_error_px']} px, "
               f"GSD {summary['gsd_mm']} mm")
        if "median_surface_error_mm" in summary:
            msg += (f"; surface error {summary['median_surface_error_mm']} mm, drift {summary['drift_raw_m']} -> "
                    f"{summary.get('drift_corrected_m')} m")
        typer.echo(msg)
