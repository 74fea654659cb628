"""CUDA dense stage: COLMAP patch-match stereo and fusion through pycolmap (the machines with a GPU).

Written against pycolmap 4.x (`undistort_images`, `patch_match_stereo`, `stereo_fusion`). It needs a CUDA
build of pycolmap (`pycolmap.has_cuda`); the project's CI and its CPU edge boxes never reach it. It has not
been run on a GPU in this repository's history yet: see the issue note.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from edgerecon.tasks.errors import EdgereconError
from edgerecon.tasks.recon.config import ReconConfig

logger = logging.getLogger(__name__)


def write_patch_match_config(mvs_dir: Path, image_names: list[str]) -> Path:
    """`stereo/patch-match.cfg` naming every other image as a source of each reference image. COLMAP's
    undistorter picks sources by shared sparse points, and a wide-baseline rig may have none."""
    cfg = mvs_dir / "stereo" / "patch-match.cfg"
    lines = []
    for name in image_names:
        lines += [name, ", ".join(n for n in image_names if n != name)]
    cfg.write_text("\n".join(lines) + "\n")
    return cfg


def prepare_workspace(workdir: Path, sparse_dir: Path) -> Path:
    """Undistort the task's images (`workdir/images`) with the known-pose model in `sparse_dir` into a COLMAP
    dense workspace `workdir/mvs` and write its patch-match configuration. Runs on CPU; returns the
    workspace folder."""
    import pycolmap

    mvs = workdir / "mvs"
    pycolmap.undistort_images(mvs, sparse_dir, workdir / "images", output_type="COLMAP")
    model = pycolmap.Reconstruction(mvs / "sparse")
    write_patch_match_config(mvs, sorted(im.name for im in model.images.values()))
    return mvs


def dense_cuda(
    workdir: Path, sparse_dir: Path, depth_range: tuple[float, float], config: ReconConfig
) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Undistort the task's images (`workdir/images`) with the known-pose model in `sparse_dir` into a dense
    workspace, run patch match (photometric then geometric consistency) within `depth_range`, fuse.
    Returns world points (N, 3), BGR colours (N, 3) uint8 and seconds per sub-stage."""
    import pycolmap

    if not pycolmap.has_cuda:
        raise EdgereconError("dense_cuda needs a CUDA build of pycolmap (pycolmap.has_cuda is False)")
    stages: dict[str, float] = {}
    t = time.perf_counter()
    mvs = prepare_workspace(workdir, sparse_dir)
    stages["undistort_s"] = time.perf_counter() - t

    t = time.perf_counter()
    pm = pycolmap.PatchMatchOptions()
    pm.depth_min, pm.depth_max = float(depth_range[0]), float(depth_range[1])
    pm.geom_consistency = True
    pm.filter = True
    pycolmap.patch_match_stereo(mvs, workspace_format="COLMAP", pmvs_option_name="option-all", options=pm)
    stages["patch_match_s"] = time.perf_counter() - t

    t = time.perf_counter()
    fo = pycolmap.StereoFusionOptions()
    fo.num_threads = config.num_threads
    fused_dir = mvs / "fused"
    fused_dir.mkdir(exist_ok=True)
    fused = pycolmap.stereo_fusion(
        fused_dir,
        mvs,
        workspace_format="COLMAP",
        pmvs_option_name="option-all",
        input_type="geometric",
        options=fo,
        output_type="bin",
    )
    stages["stereo_fusion_s"] = time.perf_counter() - t
    pts = list(fused.points3D.values())
    xyz = np.array([p.xyz for p in pts], np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
    bgr = np.ascontiguousarray(rgb[:, ::-1])
    logger.info("cuda patch match: %d fused points", len(xyz))
    return xyz, bgr, stages
