"""How a task is reconstructed: `ReconConfig`, the presets by name, and `PIPELINE_VERSION`, the rules
outside the configuration that every cache keyed by `ReconConfig.key()` also depends on. The pipeline's
steps (`reconstruct`, `static_background`, `holdout`, `rig`, `cuda_mvs`) all read their settings from here;
`tasks.recon.reconstruct` re-exports it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

import numpy as np
from edgerecon.tasks.capture.session import SceneInfo, scene_bbox
from edgerecon.tasks.recon.hull import HullOptions
from edgerecon.tasks.recon.stereo import StereoOptions

# Bump when a rule outside ReconConfig changes what a configuration reconstructs (e.g. `rig`'s method
# thresholds): every cache keyed by `ReconConfig.key()` is then rebuilt instead of reused stale.
PIPELINE_VERSION = 3
FOREGROUND_MODES = ("full", "split")
METHODS = ("auto", "stereo", "hull", "fused")  # how the foreground is reconstructed (auto: from the rig)
SILHOUETTES = ("difference", "grabcut")
BACKGROUNDS = ("median", "still")  # how the static background frames are made (split mode)


@dataclass(frozen=True)
class ReconConfig:
    """How a task is reconstructed. Frozen and picklable (it travels to Dask workers)."""

    # Run the known-pose sparse stage (it gives the depth range when the scene has none); "auto": where the
    # rig says it pays (`rig.sparse_pays`: not with a known depth range, not on rigs too wide for SIFT).
    sparse: bool | str = True
    sift_max_features: int = 4096
    sift_max_image_size: int = 1024  # SIFT on copies at most this long (2.2x faster at 1080p, as many points)
    min_tri_angle: float = 1.5
    stereo: StereoOptions = field(default_factory=StereoOptions)
    depth_range: tuple[float, float] | None = None  # overrides the session's scene.depth_range
    default_depth_range: tuple[float, float] = (0.5, 12.0)  # metres, when neither scene nor sparse says
    use_bbox: bool = True  # narrow each pair's disparities to the scene's bounding box when it has one
    voxel: float | None = None  # fusion voxel in metres; None: `voxel_pixels` pixels at the mean depth
    voxel_pixels: float = 2.0  # fusion voxel in pixels at the mean depth (1080p clouds stay ~1M points)
    outlier_std: float | None = None  # statistical outlier removal (costs recall and time here)
    min_points: int = 200  # fewer fused points than this: the task failed
    min_sparse_points: int = 0  # fewer triangulated points than this: the task failed (0: never)
    black_level: float = 8.0  # a frame whose mean and std are both below this is black
    min_image_std: float = 3.0  # a frame whose grey-level std is below this is textureless
    # "split": the static background once per r (cached under out_dir/background), then only the pixels
    # that changed; "full": every task from scratch. Split was chosen as the default on measurement: on the
    # rendered walk scene it scored the same F (0.90 at r = 1) in a tenth of the per-task time at 1080p.
    foreground: str = "split"
    background_timestamps: int = 9  # frames whose per-pixel median is the background (split mode)
    # "median": the per-pixel median of those frames; "still": each pixel's median over the frames in which
    # it did not move (`static_background.still_median`). A person who moves about in place covers the
    # middle of the frame in most frames, and the plain median keeps them there: every difference mask then
    # holds a "ghost" where the median person stands, consistent across views, that the hull carves as a
    # person. Pixels that never stand still keep the plain median.
    background: str = "still"
    # The static scene of a rig whose neighbours are too far apart for `stereo` (a surround rig, 60-90
    # degrees between neighbours): matched once per session with these wider pairs, so what is still (a
    # casualty lying still, a person who never leaves the median background, furniture) is in the cloud
    # instead of nothing. No speckle filter: at these angles a limb is a small disparity segment apart from
    # the room behind it, and a 100-pixel speckle window removed most of the person; instead a point two
    # other pairs see through is dropped (`free_space`). Measured on issue 20's frozen scene (rendered
    # surround rig, 4 cameras 86 degrees apart, 640x360, every frame the same), actor recall / cloud
    # precision at 5 cm, r = 1, preset default: no pair before (0 / -); speckle filter on 0.52 / 0.83;
    # off 0.80 / 0.70; off with free_space 2 (this) 0.79 / 0.76 (preset fast, the benchmark's: 0.78 /
    # 0.70), 1 0.72 / 0.84. Frozen at other timestamps, the same order: walk t = 10 0.89 / 0.72, 0.88 /
    # 0.77 (this); handshake t = 20 0.58 / 0.65, 0.54 / 0.72; pickup t = 15
    # (bent over the box) 0.26 / 0.64, 0.20 / 0.71. Plane sweep with multi-view NCC and space carving from
    # 4 views did worse (issue 20's note). None: such a rig's static scene stays empty.
    background_stereo: StereoOptions | None = field(
        default_factory=lambda: StereoOptions(
            neighbours=2,
            max_pair_angle=95.0,
            uniqueness=5,
            speckle_window=0,
            free_space=2,
            free_space_tolerance=0.1,
        )
    )
    # Coarser scales (shares of the background's ratio) the wide pairs of `background_stereo` also match at,
    # their points united with the full-scale ones before fusing: SGBM's window finds nothing inside a
    # uniform patch wider than itself (the torso of a rendered actor, a plain coat), the same window at half
    # the size spans it. Issue 20's frozen surround scenes, actor recall / cloud precision at 5 cm, r = 1,
    # preset fast, () -> (0.5,): walk t = 25 0.78 / 0.70 -> 0.82 / 0.66; walk t = 10 0.87 / 0.71 -> 0.90 /
    # 0.69; handshake t = 20 0.53 / 0.69 -> 0.58 / 0.67; pickup t = 15 0.19 / 0.68 -> 0.26 / 0.66; with 0.25
    # as well +0.01-0.06 more, at a further -0.01 precision. SGBM parameters did not move it (block 3 / 7,
    # texture 0.5, uniqueness 2, canvas 1.6, LR 2 px: 0.75-0.78). The arc's background (`stereo`) is not
    # affected.
    background_scales: tuple[float, ...] = (0.5,)
    background_motion_s: float = 0.1  # seconds between the frames compared for motion (>= one timestamp)
    foreground_threshold: float = 25.0  # grey-level difference to the background that marks foreground
    foreground_dilate: int = 15  # pixels at r = 1, scaled by r
    # The held-out view's judge silhouette: "difference" (the undilated mask as it is) or "grabcut" (completed
    # by `background.refine_silhouette`: where the background still holds a barely moving part of the person,
    # the difference mask alone is an outline with holes). The hull carves with the difference masks closed
    # and filled instead (`HullOptions.fill_share`).
    silhouette: str = "grabcut"
    keep_workspace: bool = False  # keep the images and COLMAP database next to the model
    num_threads: int = -1
    # Foreground method (split mode): "stereo" (neighbour pairs), "hull" (visual hull + photo-consistency),
    # "fused" (the hull's surface and the stereo points inside it), "auto" (`rig.choose_method`). The hull
    # needs the split mode's silhouettes: in "full" mode every method runs as stereo (the record says why).
    method: str = "auto"
    # Motion misses whoever keeps still (issue 20): with a person segmenter's model installed
    # (`tasks/recon/person_masks.py`), the people it finds that motion does not hold are carved as a hull
    # of their own beside the motion hull (`reconstruct._still_hull`), and the held-out judge of that hull
    # counts them. The record says which sources ran (details["silhouettes"]) and what they gave
    # (details["still_hull"]).
    # Only the person components motion does not hold join (`person_masks.still_people`), in a hull apart.
    # Held-out IoU on pose2sim_single (11 timestamps, r = 1, judged against the motion masks completed by
    # GrabCut): motion only 0.660; every person pixel united with the motion masks 0.532 (the segmenter's
    # margins widen every silhouette); those components united with them 0.606 (its blobs on mats and boxes
    # add phantom parts where three views line up with the moving person); carved apart 0.641 (the judge
    # then also counts the still bystander whom only two cameras see).
    person_masks: bool = True
    hull: HullOptions = field(default_factory=HullOptions)
    # Stereo foreground (split mode) kept only where it is silhouette-consistent: a point must project inside
    # the undilated difference mask (grown by `silhouette_tolerance_px` pixels at the task's r) of every
    # camera that sees it. Stereo matches inside dilated masks, and the margin's mismatches land anywhere
    # in the room: on the rendered walk arc this filter took the actors' F from 0.58 to 0.95 (precision
    # 0.41 -> 0.96 at recall 0.98; `benchmarks/reconstruction.py`).
    silhouette_filter: bool = True
    silhouette_tolerance_px: int = 2
    # Leave one camera out (split mode): the foreground again from the other cameras, scored in the left-out
    # camera's view (`tasks.recon.holdout`); the record's details["holdout"], stage `holdout_s`.
    holdout: bool = True

    def __post_init__(self) -> None:
        if self.foreground not in FOREGROUND_MODES:
            raise ValueError(f"{self.foreground=} but expected one of {FOREGROUND_MODES}")
        if self.silhouette not in SILHOUETTES:
            raise ValueError(f"{self.silhouette=} but expected one of {SILHOUETTES}")
        if self.method not in METHODS:
            raise ValueError(f"{self.method=} but expected one of {METHODS}")
        if self.background not in BACKGROUNDS:
            raise ValueError(f"{self.background=} but expected one of {BACKGROUNDS}")
        if not all(0.0 < s < 1.0 for s in self.background_scales):
            raise ValueError(
                f"{self.background_scales=} but expected shares in (0, 1) of the background's ratio"
            )
        if not self.background_motion_s > 0:
            raise ValueError(f"{self.background_motion_s=} but expected a positive number of seconds")
        if not (isinstance(self.sparse, bool) or self.sparse == "auto"):
            raise ValueError(f'{self.sparse=} but expected True, False or "auto"')
        if self.depth_range is not None and not (0 < self.depth_range[0] < self.depth_range[1]):
            raise ValueError(f"{self.depth_range=} must satisfy 0 < near < far")

    def bbox(self, scene: SceneInfo | None) -> tuple[np.ndarray, np.ndarray] | None:
        """The box stereo narrows its disparities to: the scene's (`session.scene_bbox`), unless `use_bbox`
        is off."""
        return scene_bbox(scene) if self.use_bbox else None

    def key(self) -> str:
        """A short hash of every setting and of PIPELINE_VERSION: a recorded result (and every cache keyed
        by it: backgrounds, F(r) and server profiles, references) is reused only for the same
        configuration run by the same pipeline rules."""
        blob = json.dumps(
            {**dataclasses.asdict(self), "pipeline": PIPELINE_VERSION}, sort_keys=True, default=str
        )
        return hashlib.sha1(blob.encode()).hexdigest()[:12]


RECON_PRESETS: dict[str, ReconConfig] = {
    # fast: the sparse stage only where the rig says it pays (with the scene's depth range it never does)
    "fast": ReconConfig(
        sparse="auto",
        stereo=StereoOptions(block_size=7, stride=2, two_way=False),
        voxel_pixels=3.0,
        hull=HullOptions(voxel_pixels=3.0),
    ),
    "default": ReconConfig(hull=HullOptions(voxel_pixels=2.0)),
    "quality": ReconConfig(
        sift_max_features=8192,
        sift_max_image_size=-1,
        stereo=StereoOptions(neighbours=2, min_views=2),
        voxel_pixels=1.0,
        hull=HullOptions(voxel_pixels=2.0),  # 1 px would be ~10M voxels for a person
    ),
    "full": ReconConfig(foreground="full"),
}
# The preset the session flow reconstructs with by default, and so the one `edgerecon gold` builds its
# references with: a reference is only comparable with reconstructions of its own configuration.
DEFAULT_PRESET = "fast"


def preset_config(preset: str | None) -> ReconConfig:
    """The configuration of a preset name; None means the library default (`RECON_PRESETS["default"]`),
    as `flows.work.reconstruct(preset=None)` and `reconstruct_task(config=None)` use it."""
    if preset is None:
        return RECON_PRESETS["default"]
    if preset not in RECON_PRESETS:
        raise ValueError(f"{preset=} but expected one of {sorted(RECON_PRESETS)}")
    return RECON_PRESETS[preset]


def preset_name(config_or_key: ReconConfig | str) -> str | None:
    """The name of the preset whose configuration (or `key()`) this is; None for a custom one."""
    key = config_or_key if isinstance(config_or_key, str) else config_or_key.key()
    return next((name for name, cfg in RECON_PRESETS.items() if cfg.key() == key), None)
