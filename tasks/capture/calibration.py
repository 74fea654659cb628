"""Calibration importers. Every importer returns `Camera`s in one convention: OpenCV camera frame
(x right, y down, z forward), world-to-camera (x_cam = R X + t), metres, pixels with pixel centres on
integer coordinates.

Formats: `qualisys` (.qca.txt XML), `caliscope` (camera_array.toml), `middlebury` (*_par.txt),
`colmap` (a folder with cameras.txt and images.txt), and `edgerecon` (cameras inline in session.toml).
`cameras_from_manifest` wires them into a session manifest (docs/session-format.md).
"""

from __future__ import annotations

import logging
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from edgerecon.tasks.capture.camera import Camera
from edgerecon.tasks.capture.frames import imread
from edgerecon.tasks.capture.manifest import camera_entries, inside, integer, show, table
from edgerecon.tasks.errors import CalibrationError, SessionError

logger = logging.getLogger(__name__)

# Qualisys cameras look down their -z with y up; OpenCV's look down +z with y down: a turn of pi about x.
_FLIP_X = np.diag([1.0, -1.0, -1.0])
# `rotation_count`: quarter turns, -3..3 (a larger count is a typo, not a turn the recording needed).
MAX_TURNS = 3


# ----------------------------------------------------------------------------------------------- Qualisys
def read_qualisys(path: str | Path) -> list[Camera]:
    """Cameras of a Qualisys `.qca.txt` calibration (XML), active ones in file order, id = `serial`.

    Units and conventions (checked on pose2sim_single: the four optical axes meet within 0.11 m):
    intrinsics are in 1/64 pixel, relative to the sensor; the video window `fov_video` gives the image
    size and the offset of the principal point. `transform` holds the camera centre in millimetres and a
    camera-to-world rotation whose attributes r11, r12, r13 fill its first *column*; the camera frame is
    OpenCV's turned by pi about x. Distortion coefficients are dimensionless (normalised image
    coordinates) and are kept as stored (Pose2Sim divides them by 64 too; that makes them negligible).
    """
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise CalibrationError(f"Qualisys calibration cannot be parsed: {exc}", file=path) from exc
    cams = []
    for i, node in enumerate(root.iter("camera")):
        serial = node.get("serial") or f"cam{i + 1:02d}"
        if node.get("active", "1") != "1":
            logger.info("Qualisys camera %s is inactive in %s: skipped", serial, path)
            continue
        try:
            cams.append(_qualisys_camera(node, serial, path))
        except (TypeError, ValueError, AttributeError, KeyError, OverflowError) as exc:
            raise CalibrationError(
                f"Qualisys camera entry is malformed: {exc}", file=path, camera=serial
            ) from exc
    if not cams:
        raise CalibrationError("Qualisys calibration holds no active cameras", file=path)
    return cams


def _qualisys_camera(node: ET.Element, serial: str, path: Path) -> Camera:
    fov = _attrs(node, "fov_video")
    intr = _attrs(node, "intrinsic")
    tr = _attrs(node, "transform")
    left, top = fov["left"], fov["top"]
    width, height = int(fov["right"] - left + 1), int(fov["bottom"] - top + 1)
    K = np.array(
        [
            [intr["focalLengthU"] / 64.0, intr.get("skew", 0.0) / 64.0, intr["centerPointU"] / 64.0 - left],
            [0.0, intr["focalLengthV"] / 64.0, intr["centerPointV"] / 64.0 - top],
            [0.0, 0.0, 1.0],
        ]
    )
    dist = np.array(
        [
            intr.get("radialDistortion1", 0.0),
            intr.get("radialDistortion2", 0.0),
            intr.get("tangentalDistortion1", 0.0),
            intr.get("tangentalDistortion2", 0.0),
            intr.get("radialDistortion3", 0.0),
        ]
    )
    # Stored by column: r11 r12 r13 is the first column of the camera-to-world rotation M.
    M = np.array([[tr[f"r{j}{i}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
    centre = np.array([tr["x"], tr["y"], tr["z"]]) / 1000.0
    R = _FLIP_X @ M.T
    return Camera(serial, K, dist, R, -R @ centre, width, height, source_file=str(path))


def _attrs(node: ET.Element, tag: str) -> dict[str, float]:
    child = node.find(tag)
    if child is None:
        raise KeyError(f"<{tag}> is missing")
    out = {}
    for k, v in child.attrib.items():
        try:
            out[k] = float(v)
        except ValueError:
            raise ValueError(f"<{tag} {k}={v[:40]!r}> is not a number") from None
        if not np.isfinite(out[k]):
            raise ValueError(f"<{tag} {k}={v[:40]!r}> is not finite")
    return out


# ----------------------------------------------------------------------------------------------- caliscope
def read_caliscope(path: str | Path, *, turned: bool = True) -> list[Camera]:
    """Cameras of a caliscope `camera_array.toml`, id `cam_<cam_id>` (the name of its video), `ignore`d
    ones left out. The file describes the frames as recorded; with `turned` (default) each camera is
    turned by its `rotation_count` (`Camera.rotated`) to describe the upright frames that
    `RotatedSource` delivers."""
    path = Path(path)
    out = []
    for cam_id, entry in _caliscope_entries(path):
        try:
            size = entry["size"]
            if not isinstance(size, list) or len(size) != 2:
                raise ValueError(f"size = {size!r:.60} but expected [width, height]")
            rot = _floats(entry["rotation"], "rotation")
            if rot.shape == (3,):  # older caliscope files store a Rodrigues vector
                import cv2

                rot = np.asarray(cv2.Rodrigues(rot)[0], dtype=np.float64)
            cam = Camera(
                cam_id,
                _floats(entry["matrix"], "matrix"),
                _floats(entry.get("distortions", [0.0] * 5), "distortions"),
                rot,
                _floats(entry["translation"], "translation"),
                _whole(size[0], "size[0]"),
                _whole(size[1], "size[1]"),
                source_file=str(path),
            )
        except (KeyError, TypeError, ValueError, IndexError, OverflowError) as exc:
            raise CalibrationError(
                f"caliscope camera entry is malformed: {exc!r}", file=path, camera=cam_id
            ) from exc
        out.append(cam.rotated(_turns(entry, path, cam_id)) if turned else cam)
    if not out:
        raise CalibrationError("caliscope camera array holds no cameras", file=path)
    return out


def _floats(value: object, key: str) -> np.ndarray:
    if isinstance(value, str | bytes | dict | bool):
        raise TypeError(f"{key} = {value!r:.60} but expected numbers")
    return np.asarray(value, dtype=np.float64)


def _whole(value: object, key: str) -> int:
    if isinstance(value, bool) or not (
        isinstance(value, int) or (isinstance(value, float) and np.isfinite(value) and value.is_integer())
    ):
        raise ValueError(f"{key} = {value!r:.60} but expected a whole number")
    return int(value)


def _turns(entry: dict[str, Any], path: Path, cam_id: str) -> int:
    return integer(
        entry,
        "rotation_count",
        0,
        path,
        minimum=-MAX_TURNS,
        maximum=MAX_TURNS,
        camera=cam_id,
        error=CalibrationError,
    )


def caliscope_turns(path: str | Path) -> dict[str, int]:
    """Each camera's `rotation_count`: quarter turns clockwise the recorded frames need (-1 = one
    counter-clockwise turn). Checked on caliscope_4cam: after the turns every camera's image "up"
    points along the same world direction."""
    path = Path(path)
    return {cam_id: _turns(e, path, cam_id) for cam_id, e in _caliscope_entries(path)}


def _caliscope_entries(path: Path) -> list[tuple[str, dict[str, Any]]]:
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationError(f"caliscope camera array cannot be read: {exc}", file=path) from exc
    cameras = data.get("cameras") or {}
    if not isinstance(cameras, dict):
        raise CalibrationError(f"[cameras] = {cameras!r:.60} but expected a table of cameras", file=path)
    entries = []
    for key, entry in cameras.items():
        if not isinstance(entry, dict):
            raise CalibrationError(f"[cameras.{key}] = {entry!r:.60} but expected a table", file=path)
        cam_id = f"cam_{entry.get('cam_id', key)}"
        if entry.get("ignore", False):
            logger.info("caliscope camera %s is marked ignore in %s: skipped", cam_id, path)
            continue
        entries.append((cam_id, entry))
    return entries


# ----------------------------------------------------------------------------------------------- Middlebury
def read_middlebury(path: str | Path, image_size: tuple[int, int] | None = None) -> list[Camera]:
    """Cameras of a Middlebury `*_par.txt` (first line: count; then `name k(9) r(9) t(3)`, P = K [R t]),
    id = the image name without suffix. The size is read from the image beside the file unless given."""
    path = Path(path)
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"Middlebury parameter file cannot be read: {exc}", file=path) from exc
    if not lines:
        raise CalibrationError("Middlebury parameter file is empty", file=path)
    rows = lines[1:] if len(lines[0]) == 1 else lines
    cams = []
    for row in rows:
        name = row[0]
        cam_id = Path(name).stem
        if len(row) != 22:
            raise CalibrationError(
                f"line has {len(row)} fields, expected 22 (name k(9) r(9) t(3))", file=path, camera=cam_id
            )
        try:
            vals = np.array([float(v) for v in row[1:]])
        except ValueError as exc:
            raise CalibrationError(f"line holds a non-number: {exc}", file=path, camera=cam_id) from exc
        w, h = image_size or _image_size(path.parent / name, path, cam_id)
        cams.append(
            Camera(
                cam_id,
                vals[:9].reshape(3, 3),
                np.zeros(5),
                vals[9:18].reshape(3, 3),
                vals[18:],
                w,
                h,
                str(path),
            )
        )
    return cams


def _image_size(image: Path, calib: Path, cam_id: str) -> tuple[int, int]:
    if not image.resolve().is_relative_to(calib.parent.resolve()):
        raise CalibrationError(
            f"image {image} named by the calibration lies outside its folder", file=calib, camera=cam_id
        )
    try:
        img = imread(image, camera=cam_id)
    except SessionError as exc:
        raise CalibrationError(
            f"image {image.name} named by the calibration is missing or unreadable: {exc.reason}",
            file=calib,
            camera=cam_id,
        ) from exc
    return img.shape[1], img.shape[0]


# ----------------------------------------------------------------------------------------------- COLMAP
# model name -> how its parameters map to (fx, fy, cx, cy, dist)
_COLMAP_MODELS: dict[
    str, tuple[int, Callable[[list[float]], tuple[float, float, float, float, list[float]]]]
] = {
    "SIMPLE_PINHOLE": (3, lambda p: (p[0], p[0], p[1], p[2], [])),
    "PINHOLE": (4, lambda p: (p[0], p[1], p[2], p[3], [])),
    "SIMPLE_RADIAL": (4, lambda p: (p[0], p[0], p[1], p[2], [p[3], 0.0, 0.0, 0.0])),
    "RADIAL": (5, lambda p: (p[0], p[0], p[1], p[2], [p[3], p[4], 0.0, 0.0])),
    "OPENCV": (8, lambda p: (p[0], p[1], p[2], p[3], p[4:8])),
    # COLMAP's k1 k2 p1 p2 k3 k4 k5 k6 is OpenCV's rational model in OpenCV's own order.
    "FULL_OPENCV": (12, lambda p: (p[0], p[1], p[2], p[3], p[4:12])),
}


def read_colmap_text(folder: str | Path) -> list[Camera]:
    """Cameras of a COLMAP text model (`cameras.txt`, `images.txt` in `folder`), one per image in
    image-id order, id = the image name without suffix. COLMAP puts pixel centres at +0.5 and stores
    world-to-camera poses as QW QX QY QZ TX TY TZ; both are converted (cx_opencv = cx_colmap - 0.5)."""
    folder = Path(folder)
    cam_file, img_file = folder / "cameras.txt", folder / "images.txt"
    intr: dict[int, tuple[np.ndarray, np.ndarray, int, int]] = {}
    for ln in _colmap_lines(cam_file, keep_blank=False):
        try:
            cid, entry = _colmap_camera(ln.split(), cam_file)
        except (ValueError, IndexError) as exc:
            raise CalibrationError(f"camera line {ln!r} is malformed: {exc}", file=cam_file) from exc
        intr[cid] = entry
    lines = _colmap_lines(img_file, keep_blank=True)
    cams: list[tuple[int, Camera]] = []
    i = 0
    while i < len(lines):
        f = lines[i].split()
        if len(f) < 10:
            i += 1
            continue
        try:
            image_id, cid, name = int(f[0]), int(f[8]), " ".join(f[9:])
            q, t = [float(v) for v in f[1:5]], [float(v) for v in f[5:8]]
        except ValueError as exc:
            raise CalibrationError(f"image line {lines[i]!r} is malformed: {exc}", file=img_file) from exc
        i += 2  # the next line lists the image's 2D points (possibly empty)
        if cid not in intr:
            raise CalibrationError(
                f"image {name} names camera {cid}, absent from cameras.txt",
                file=img_file,
                camera=Path(name).stem,
            )
        K, dist, w, h = intr[cid]
        cams.append(
            (
                image_id,
                Camera(Path(name).stem, K, dist, quat_to_rotation(q), np.array(t), w, h, str(img_file)),
            )
        )
    if not cams:
        raise CalibrationError("COLMAP model holds no images", file=img_file)
    ids = [c.id for _, c in cams]
    if len(set(ids)) != len(ids):
        raise CalibrationError(f"image names do not give unique camera ids: {ids}", file=img_file)
    return [c for _, c in sorted(cams, key=lambda ic: ic[0])]


def _colmap_camera(f: list[str], cam_file: Path) -> tuple[int, tuple[np.ndarray, np.ndarray, int, int]]:
    cid = int(f[0])
    model, w, h, params = f[1], int(f[2]), int(f[3]), [float(v) for v in f[4:]]
    if model not in _COLMAP_MODELS:
        raise CalibrationError(
            f"camera model {model} is not supported ({sorted(_COLMAP_MODELS)})",
            file=cam_file,
            camera=str(cid),
        )
    n, conv = _COLMAP_MODELS[model]
    if len(params) != n:
        raise CalibrationError(
            f"{model} takes {n} parameters, got {len(params)}", file=cam_file, camera=str(cid)
        )
    fx, fy, cx, cy, dist = conv(params)
    K = np.array([[fx, 0.0, cx - 0.5], [0.0, fy, cy - 0.5], [0.0, 0.0, 1.0]])
    return cid, (K, np.asarray([*dist, *[0.0] * (5 - len(dist))], dtype=np.float64), w, h)


def write_colmap_text(cameras: list[Camera], folder: str | Path, image_suffix: str = ".png") -> Path:
    """Write cameras as a COLMAP text model (one PINHOLE or OPENCV camera and one image each, no points).
    Returns the folder. Distortion beyond OpenCV's first four terms is not representable: an error."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cam_lines, img_lines = [], []
    for i, c in enumerate(cameras, start=1):
        fx, fy, cx, cy = (float(v) for v in (c.K[0, 0], c.K[1, 1], c.K[0, 2] + 0.5, c.K[1, 2] + 0.5))
        if abs(c.K[0, 1]) > 1e-12:
            raise CalibrationError("COLMAP models have no skew", camera=c.id, file=c.source_file)
        if c.dist.size > 4 and np.any(c.dist[4:]):
            raise CalibrationError(
                f"distortion {c.dist.tolist()} needs more than OPENCV's k1 k2 p1 p2", camera=c.id
            )
        if np.any(c.dist[:4]):
            cam_lines.append(
                f"{i} OPENCV {c.width} {c.height} {fx!r} {fy!r} {cx!r} {cy!r} "
                + " ".join(repr(float(v)) for v in c.dist[:4])
            )
        else:
            cam_lines.append(f"{i} PINHOLE {c.width} {c.height} {fx!r} {fy!r} {cx!r} {cy!r}")
        q = rotation_to_quat(c.R)
        img_lines.append(
            f"{i} " + " ".join(repr(float(v)) for v in (*q, *c.t)) + f" {i} {c.id}{image_suffix}\n"
        )
    (folder / "cameras.txt").write_text(
        "# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n" + "\n".join(cam_lines) + "\n"
    )
    (folder / "images.txt").write_text(
        "# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n# POINTS2D[]\n" + "\n".join(img_lines)
    )
    return folder


def _colmap_lines(path: Path, *, keep_blank: bool) -> list[str]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"COLMAP model file cannot be read: {exc}", file=path) from exc
    return [ln for ln in text.splitlines() if not ln.startswith("#") and (keep_blank or ln.strip())]


def quat_to_rotation(q: list[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (qw, qx, qy, qz), normalised first."""
    # A zero, huge or inf quaternion gives NaN or inf here: Camera refuses it with the camera's name.
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternion (qw, qx, qy, qz), qw >= 0, of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return -q if w < 0 else q


# ----------------------------------------------------------------------------------------------- manifest
IMPORTERS: dict[str, Callable[[Path], list[Camera]]] = {
    "qualisys": read_qualisys,
    "caliscope": read_caliscope,
    "middlebury": read_middlebury,
    "colmap": read_colmap_text,
}
FORMATS = (*IMPORTERS, "edgerecon")


def cameras_from_manifest(data: dict[str, Any], root: Path, manifest: Path) -> list[Camera]:
    """The session's cameras, in manifest order (see `cameras_and_turns`)."""
    return cameras_and_turns(data, root, manifest)[0]


def cameras_and_turns(
    data: dict[str, Any], root: Path, manifest: Path
) -> tuple[list[Camera], dict[str, int]]:
    """The session's cameras in manifest order, describing the frames as the sources deliver them, and
    per camera the quarter turns clockwise its frames get. Cameras come inline (`edgerecon`: K, R, t, ...
    in each [[cameras]] entry) or from the `[calibration]` file, matched by name: `calibration_id`
    (default: the camera's own id). Never by file order: a name that does not match, or a calibration
    for another number of cameras than the session has, is an error listing both sides."""
    entries = camera_entries(data, manifest)
    cal = table(data, "calibration", manifest)
    fmt = "edgerecon" if cal is None else cal.get("format", "")
    if fmt not in FORMATS:
        raise CalibrationError(
            f"calibration format {show(fmt)} is unknown; known: {list(FORMATS)}", file=manifest
        )
    turns = {
        str(e["id"]): integer(
            e, "rotation_count", 0, manifest, minimum=-MAX_TURNS, maximum=MAX_TURNS, camera=str(e["id"])
        )
        for e in entries
    }
    if cal is None or fmt == "edgerecon":
        cams = [Camera.from_dict(e, source_file=str(manifest)) for e in entries]
        return [c.rotated(turns[c.id]) for c in cams], turns
    path = inside(root, cal.get("path"), manifest)
    raw = read_caliscope(path, turned=False) if fmt == "caliscope" else IMPORTERS[fmt](path)
    if fmt == "caliscope":
        file_turns = caliscope_turns(path)
        turns = {
            str(e["id"]): integer(
                e,
                "rotation_count",
                file_turns.get(_key(e), 0),
                manifest,
                minimum=-MAX_TURNS,
                maximum=MAX_TURNS,
                camera=str(e["id"]),
            )
            for e in entries
        }
    matched = match_cameras(entries, raw, path)
    return [c.rotated(turns[c.id]) for c in matched], turns


def _key(entry: dict[str, Any]) -> str:
    return str(entry.get("calibration_id", entry["id"]))


def match_cameras(entries: list[dict[str, Any]], file_cams: list[Camera], calib: Path) -> list[Camera]:
    """The calibration file's cameras for the manifest's entries, renamed to the entries' ids. Matched
    by name only (`calibration_id`, else `id`): pairing by file order would swap the poses of cameras
    whose names did match, silently, whenever one name differs."""
    ids = [str(e["id"]) for e in entries]
    keys = [_key(e) for e in entries]
    names = [c.id for c in file_cams]
    both = f"the session's cameras {ids} (calibration names {keys}) vs the calibration's {names}"
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise CalibrationError(f"calibration names cameras {repeated} more than once: {both}", file=calib)
    if len(file_cams) != len(entries):
        raise CalibrationError(
            f"calibration holds {len(file_cams)} cameras {names} but the session has "
            f"{len(entries)} videos {ids}: {both}",
            file=calib,
        )
    by_id = {c.id: c for c in file_cams}
    missing = [k for k in keys if k not in by_id]
    if missing:
        unused = [n for n in names if n not in keys]
        raise CalibrationError(
            f"calibration has no cameras {missing} (unmatched in the file: {unused}); {both}. Cameras are "
            "matched by name, never by order: set calibration_id in each [[cameras]] entry",
            file=calib,
            camera=ids[keys.index(missing[0])],
        )
    if len(set(keys)) != len(keys):
        raise CalibrationError(f"two session cameras name one calibration camera: {both}", file=calib)
    return [by_id[k].renamed(i) for k, i in zip(keys, ids, strict=True)]
