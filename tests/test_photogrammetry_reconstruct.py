"""Reconstruction on a small synthetic flight (2 cameras, 8 frames, 320 x 240): poses mode lands on the
true surface, SfM is metric without priors and removes drift, bad input is skipped and counted."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from tunnelreport.errors import BadInput
from tunnelreport.photogrammetry.colmap import FeatureOptions, MapperOptions, MatchOptions
from tunnelreport.photogrammetry.frames import FrameOptions
from tunnelreport.photogrammetry.pipeline import ReconstructOptions, read_ply, read_tum, reconstruct
from tunnelreport.photogrammetry.synthetic import Mark, SyntheticFlight, write_flight
from tunnelreport.rig import Mount

FLIGHT = SyntheticFlight(duration_s=3.5, trigger_hz=2.0, scale=0.2, marks=(Mark(4.0, 13.0, 0.06),))
OPTS = ReconstructOptions(frames=FrameOptions(min_spacing_m=0.0),
                          features=FeatureOptions(max_num_features=1500, num_threads=1),
                          matching=MatchOptions(num_threads=1), mapper=MapperOptions(num_threads=1))


def synthetic_log(tmp_path_factory, name: str = "flight", **kw) -> Path:
    """Rendered once per session per name (the mosaic tests share the default flight)."""
    path = tmp_path_factory.getbasetemp() / f"pg_{name}.mcap"
    if not path.exists():
        write_flight(path, kw.pop("flight", FLIGHT), **kw)
    return path


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    # a depth camera looking at the imaged (left) wall: the short flight never flies past what a forward one maps
    return synthetic_log(tmp_path_factory, "flight_depth", depth_hz=4.0,
                         depth_mount=Mount((0.0, 0.1, 0.0), (0.0, 0.0, 90.0)))


@pytest.fixture(scope="module")
def poses_run(log, tmp_path_factory):
    out = tmp_path_factory.mktemp("poses")
    s = reconstruct(log, out, dataclasses.replace(OPTS, mode="poses", pose_source="ground_truth"))
    return out, s


@pytest.fixture(scope="module")
def sfm_run(log, tmp_path_factory):
    out = tmp_path_factory.mktemp("sfm")
    s = reconstruct(log, out, dataclasses.replace(OPTS, mode="sfm"))
    return out, s


def test_known_pose_triangulation_lands_on_true_surface(poses_run):
    out, s = poses_run
    assert s["frames"] == 8 and s["registered_pct"] == 100.0
    assert s["points"] > 300
    # GSD ~ 2.5 m / 178 px = 14 mm; sub-pixel SIFT on ideal renders lands well inside one GSD
    assert s["median_surface_error_mm"] < 0.5 * s["gsd_mm"]
    assert s["mean_reprojection_error_px"] < 1.0
    assert len(read_ply(out / "points.ply")) == s["points"]
    for f in ("cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin"):
        assert (out / "sparse" / f).exists()
    pc = pytest.importorskip("pycolmap")
    rec = pc.Reconstruction(str(out / "sparse"))
    assert rec.num_points3D() == s["points"]


def test_a_clean_flight_uses_every_image(poses_run):
    _, s = poses_run
    assert s["skipped"]["skipped_undecodable"] == 0
    assert s["images"] == 16


def test_sfm_is_metric_without_priors_and_removes_drift(sfm_run):
    out, s = sfm_run
    assert s["registered_pct"] >= 95.0
    fs = json.loads((out / "frames.json").read_text())
    # the model was aligned to the drifting odometry (scale error 1.03): the alignment's scale is that
    # of the odometry, so the SfM model itself was metric (rig lever arms) to within 1 %
    assert s["alignment"]["scale"] == pytest.approx(FLIGHT.drift_scale, rel=0.01)
    assert s["drift_corrected_m"] <= 0.5 * s["drift_raw_m"]
    assert s["alignment"]["scale_source"] == "depth"  # the log has depth clouds: they set the scale
    assert s["alignment"]["applied_scale"] == pytest.approx(1.0, abs=0.01)
    assert s["median_surface_error_gt_aligned_mm"] < 2 * s["gsd_mm"]
    st, T = read_tum(out / "trajectory_tum.txt")
    assert len(st) == s["registered_frames"] == len(fs["frames"])


def test_one_camera_sfm_takes_its_scale_from_the_depth_camera(log, tmp_path):
    """One camera: no lever arm fixes the scale and the mapper's is arbitrary. The model is brought near metric
    from the camera centres, then the depth camera fixes the scale (no warning: points and trajectory agree)."""
    opts = dataclasses.replace(OPTS, mode="sfm", frames=dataclasses.replace(OPTS.frames, cameras=("left",)))
    s = reconstruct(log, tmp_path, opts)
    assert s["registered_pct"] >= 95.0
    al = s["alignment"]
    assert al["scale_source"] == "depth" and "warning" not in al
    assert al["depth_scale"]["ratio"] == pytest.approx(1.0, abs=0.05)  # the centres already made it ~metric
    assert s["drift_corrected_m"] <= 0.5 * s["drift_raw_m"]
    assert s["median_surface_error_gt_aligned_mm"] < 2 * s["gsd_mm"]


def test_rerun_resumes_from_the_database(log, sfm_run):
    out, s = sfm_run
    s2 = reconstruct(log, out, dataclasses.replace(OPTS, mode="poses"))
    assert s2["features_extracted_this_run"] == 0
    assert s2["s_per_image_extract"] is None
    assert s2["points"] > 300


def test_undecodable_and_missing_camera_info_are_counted(tmp_path_factory):
    flight = dataclasses.replace(FLIGHT, duration_s=1.5, marks=())
    log = synthetic_log(tmp_path_factory, "bad", flight=flight, corrupt=frozenset({(1, "left")}),
                        no_camera_info=frozenset({"upleft"}), odometry_from_s=0.4)
    from tunnelreport.photogrammetry.frames import extract_frames

    fs = extract_frames(log, tmp_path_factory.mktemp("bad") / "images", FrameOptions(min_spacing_m=0.0))
    c = fs.counts
    assert c["skipped_no_camera_info"] == 4  # every upleft image
    assert c["skipped_no_pose"] == 1  # the left image of trigger 0 (before odometry starts)
    assert c["skipped_undecodable"] == 1
    assert len(fs.frames) == 2 and fs.recon_cameras == ("left",)
    with pytest.raises(BadInput, match="only 2 usable frame"):
        reconstruct(log, tmp_path_factory.mktemp("bad_run"), OPTS)


def test_cli_exit_2_on_too_few_frames(tmp_path_factory):
    from typer.testing import CliRunner

    from tunnelreport.cli import app

    log = synthetic_log(tmp_path_factory, "bad", flight=dataclasses.replace(FLIGHT, duration_s=1.5, marks=()),
                        corrupt=frozenset({(1, "left")}), no_camera_info=frozenset({"upleft"}), odometry_from_s=0.4)
    r = CliRunner().invoke(app, ["reconstruct", str(log), "-o", str(tmp_path_factory.mktemp("cli"))])
    assert r.exit_code != 0
    assert isinstance(r.exception, BadInput) and r.exception.exit_code == 2


def test_an_unreadable_log_fails_before_any_output(tmp_path):
    from tunnelreport.errors import LogError

    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a log")
    for log in (tmp_path / "missing.mcap", junk):
        out = tmp_path / f"out_{log.stem}"
        with pytest.raises(LogError):
            reconstruct(log, out, OPTS)
        assert not out.exists()


def test_interrupted_run_leaves_a_resumable_database(log, tmp_path, monkeypatch):
    """Ctrl-C after feature extraction (before the rig is applied): the rerun reuses every feature."""
    from tunnelreport.photogrammetry import colmap as pcm

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    opts = dataclasses.replace(OPTS, mode="poses", pose_source="ground_truth")
    with monkeypatch.context() as m:
        m.setattr(pcm, "apply_rig", interrupt)
        with pytest.raises(KeyboardInterrupt):
            reconstruct(log, tmp_path, opts)
    assert (tmp_path / "database.db").exists() and not (tmp_path / "summary.json").exists()
    s = reconstruct(log, tmp_path, opts)
    assert s["features_extracted_this_run"] == 0
    assert s["median_surface_error_mm"] < 0.5 * s["gsd_mm"]


def test_mosaic_cli_on_a_reconstruction(poses_run, tmp_path):
    from typer.testing import CliRunner

    from tunnelreport.cli import app

    out, _ = poses_run
    r = CliRunner().invoke(app, ["mosaic", str(out), "-o", str(tmp_path), "--gsd", "20", "--poses", "ground_truth",
                                 "--json"])
    assert r.exit_code == 0, r.output
    geo = json.loads(tmp_path.joinpath("georeference.json").read_text())
    assert geo["gsd_mm"] == 20.0 and geo["layers"]["visual"]["tiles"]


def test_depth_scale_makes_a_mis_scaled_model_metric(poses_run):
    """A model 5 % too large (what an odometry-scaled fit can hand over): the depth camera's ranges, each cloud
    placed with the model's own pose of its instant, give back the factor, whatever the odometry's own scale
    error (3 % here)."""
    import numpy as np

    pc = pytest.importorskip("pycolmap")
    from tunnelreport.photogrammetry.frames import FrameSet
    from tunnelreport.photogrammetry.pipeline import depth_scale

    out, _ = poses_run
    rec = pc.Reconstruction(str(out / "sparse"))
    fs = FrameSet.load(out / "frames.json")
    c = np.array([5.0, 1.0, 2.0])
    rec.transform(pc.Sim3d(1.05, pc.Rotation3d(np.eye(3)), (-0.05 * c).reshape(3, 1)))
    s, info = depth_scale(rec, fs)
    assert s is not None, info
    assert s == pytest.approx(1 / 1.05, rel=0.005)
    assert info["inliers"] >= 100
