"""Exports (issue 11): a run's reconstructed timestamps as PLY and as COLMAP text models, read back by
pycolmap with the cameras and poses they were written with.

OUT holds real reconstructions of a tiny rendered session (3 cameras, 4 timestamps, 320x180, r = 0.8)
and a report.json naming them, in the shape ``flows.report.build_report`` writes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

RECON_TS = (0, 2)  # reconstructed; 1 and 3 skipped


@pytest.fixture(scope="module")
def made(reconstructed_output) -> dict[str, Any]:
    made = reconstructed_output("export", 4, RECON_TS)
    manifest, out, records = made["manifest"], made["out"], made["records"]
    tasks = [{**rec, "epoch": 1} for rec in records.values()]
    tasks.append({"timestamp": 3, "r": 0.8, "status": "failed", "reason": "no stereo pair", "cloud": None})
    (out / "report.json").write_text(
        json.dumps(
            {
                "session": "pickup",
                "session_path": str(manifest),
                "out": str(out),
                "complete": True,
                "tasks": tasks,
            }
        )
    )
    assert all(rec["status"] == "ok" for rec in records.values()), records
    return {"session": made["session"], "out": out, "records": records}


def _cloud_points(path: str) -> int:
    import open3d as o3d

    return len(o3d.io.read_point_cloud(path).points)


def test_colmap_export_reads_back_with_the_cameras_poses_and_points_written(made, tmp_path):
    import pycolmap
    from edgerecon.flows.cli import app

    res = CliRunner().invoke(
        app, ["export", str(made["out"]), "--format", "colmap", "--timestamp", "2", "--dest", str(tmp_path)]
    )
    assert res.exit_code == 0, res.output
    root = tmp_path / "colmap" / "000002"
    model = root / "sparse" / "0"
    assert {"cameras.txt", "images.txt", "points3D.txt"} <= {p.name for p in model.iterdir()}
    assert not (tmp_path / "colmap" / "000000").exists()  # only the timestamp asked for

    rec = pycolmap.Reconstruction()
    rec.read_text(str(model))
    sess = made["session"]
    assert rec.num_cameras() == rec.num_images() == rec.num_reg_images() == len(sess.cameras)
    by_name = {img.name: img for img in rec.images.values()}
    for cam in sess.cameras:
        img = by_name[f"{cam.id}.png"]
        c = rec.camera(img.camera_id)
        # full-resolution intrinsics; COLMAP's pixel centres are OpenCV's + 0.5
        assert (c.model.name, c.width, c.height) == ("PINHOLE", cam.width, cam.height)
        np.testing.assert_allclose(
            c.params, [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2] + 0.5, cam.K[1, 2] + 0.5], atol=1e-6
        )
        pose = img.cam_from_world()  # COLMAP's world-to-camera: x_cam = R X + t, as the calibration
        np.testing.assert_allclose(pose.rotation.matrix(), cam.R, atol=1e-6)
        np.testing.assert_allclose(pose.translation, cam.t, atol=1e-6)
        frame = root / "images" / img.name  # the frame the pose belongs to, at full resolution
        import cv2

        np.testing.assert_array_equal(cv2.imread(str(frame)), sess.frame(cam.id, 2))
    total = _cloud_points(made["records"][2]["cloud"])
    assert total > 1000 and rec.num_points3D() > 0.5 * total  # most of the cloud: seen by >= 2 images
    assert (
        f"{rec.num_points3D()} points" in res.output and f"{total - rec.num_points3D()} seen by" in res.output
    )
    points = list(rec.points3D.values())
    assert len({tuple(p.color) for p in points[:500]}) > 1  # the cloud's colours, not a constant
    # Tracks: every point seen by >= 2 images, each observation a 2D point of its image that the point
    # reprojects onto within 1 px (what COLMAP's GUI needs to show it), the image's 2D point naming it back.
    lengths = np.array([p.track.length() for p in points])
    assert lengths.min() >= 2 and (lengths == len(sess.cameras)).any()
    worst = 0.0
    for pid, p in rec.points3D.items():
        for el in p.track.elements:
            img = rec.images[el.image_id]
            p2d = img.point2D(el.point2D_idx)
            assert p2d.point3D_id == pid
            worst = max(worst, float(np.linalg.norm(img.project_point(p.xyz) - p2d.xy)))
    assert worst < 1.0, worst
    assert max(p.error for p in points) < 1.0


def test_colmap_tracks_leave_out_cameras_behind_outside_and_occluded():
    """A point behind a camera, one outside its frame and one hidden behind a nearer point on the same
    pixel are not observations of that camera; the occlusion test can be switched off."""
    from edgerecon.tasks.export import colmap_model, observations
    from edgerecon.tasks.render.session import rig_cameras

    cams = rig_cameras(3, 160, 90, 20.0)
    cam = cams[1]
    ray = cam.R.T @ np.linalg.solve(cam.K, [40.0, 30.0, 1.0])  # through the centre of pixel (40, 30)
    ahead = cam.center + 3.0 * ray
    behind = cam.center - 3.0 * ray
    aside = ahead + 50.0 * cam.R[0]  # far to the right of the frame
    hidden = cam.center + 4.0 * ray  # behind `ahead` on the same pixel
    pts = np.array([ahead, behind, aside, hidden])
    mask, uv = observations(cam, pts)
    assert mask.tolist() == [True, False, False, False]
    np.testing.assert_allclose(uv[0], [40.5, 30.5], atol=1e-6)  # COLMAP's pixel: OpenCV's + 0.5
    assert observations(cam, pts, occlusion=False)[0].tolist() == [True, False, False, True]
    rec, left_out = colmap_model(cams, [f"{c.id}.png" for c in cams], pts, None)
    assert rec.num_points3D() + left_out == 4 and left_out >= 2  # behind and aside: no camera sees them
    assert all(p.track.length() >= 2 for p in rec.points3D.values())


def test_ply_export_is_each_reconstructed_cloud(made, tmp_path):
    from edgerecon.tasks.export import export

    done = export(made["out"], "ply", dest=tmp_path)
    assert [e.timestamp for e in done] == list(RECON_TS)  # not the failed 3, not the r=0.5 profile cloud
    for e in done:
        src = Path(made["records"][e.timestamp]["cloud"])
        assert e.path == tmp_path / "ply" / f"{e.timestamp:06d}.ply" and e.r == 0.8
        assert e.path.read_bytes() == src.read_bytes()
        assert e.points == _cloud_points(str(src)) and not e.kept
    again = export(made["out"], "ply", dest=tmp_path)  # idempotent: kept
    assert all(e.kept for e in again)


def test_las_export_reads_back_with_laspy_as_the_cloud(made, tmp_path):
    """`--format las`: each reconstructed cloud as LAS (Potree, CloudCompare), read back by laspy with
    the cloud's points (to the millimetre of LAS's integer coordinates) and colours (16-bit)."""
    import laspy
    from edgerecon.flows.cli import app
    from edgerecon.tasks.recording import read_cloud

    res = CliRunner().invoke(app, ["export", str(made["out"]), "--format", "las", "--dest", str(tmp_path)])
    assert res.exit_code == 0, res.output
    for ts in RECON_TS:
        pts, cols = read_cloud(Path(made["records"][ts]["cloud"]))
        las = laspy.read(tmp_path / "las" / f"{ts:06d}.las")
        assert las.header.point_count == len(pts) > 1000 and las.header.point_format.id == 2
        xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
        np.testing.assert_allclose(xyz, pts, atol=6e-4)  # millimetre coordinates, in the cloud's order
        rgb = np.stack([np.asarray(las.red), np.asarray(las.green), np.asarray(las.blue)], axis=1)
        assert cols is not None and np.array_equal(rgb, cols.astype(np.uint16) * 257)
    again = CliRunner().invoke(app, ["export", str(made["out"]), "-f", "las", "--dest", str(tmp_path)])
    assert again.exit_code == 0 and again.output.count("(already there)") == len(RECON_TS)


def test_export_refuses_a_timestamp_the_run_did_not_reconstruct(made, tmp_path):
    from edgerecon.flows.cli import app

    res = CliRunner().invoke(
        app, ["export", str(made["out"]), "-f", "colmap", "-t", "3", "--dest", str(tmp_path)]
    )
    assert res.exit_code == 2
    assert "timestamps [3] were not reconstructed" in res.output and "[0, 2]" in res.output
    assert not (tmp_path / "colmap").exists()


def test_output_without_a_report_exports_the_newest_record_per_timestamp(made, tmp_path):
    import shutil

    from edgerecon.tasks.export import reconstructed_clouds

    out = tmp_path / "run"
    shutil.copytree(made["out"] / "tasks", out / "tasks")
    clouds = reconstructed_clouds(out)
    assert sorted(clouds) == list(RECON_TS)
    assert clouds[2] == (0.8, out / "tasks" / "000002" / "r0.80" / "cloud.ply")
