"""Small capture sessions written into tmp_path by the session and validation tests: tiny videos
(cv2.VideoWriter), PNG folders, and a session.toml with inline cameras."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

W, H = 64, 48
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def shared_data(name: str) -> Path:
    """A folder of ../shared/data, or skip the test with the reason."""
    import pytest

    p = SHARED_DATA / name
    if not p.is_dir():
        pytest.skip(f"shared data {p} is absent (real captures live beside the checkout)")
    return p


def frames(n: int, size: tuple[int, int] = (W, H), seed: int = 0) -> list[np.ndarray]:
    """n BGR frames with a bright square moving across a textured background."""
    w, h = size
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 120, (h, w, 3), dtype=np.uint8)
    out = []
    for i in range(n):
        img = base.copy()
        x = (4 + 3 * i) % max(1, w - 12)
        img[h // 3 : h // 3 + 10, x : x + 10] = 255
        out.append(img)
    return out


def write_video(path: Path, n: int, size: tuple[int, int] = (W, H), fourcc: str = "mp4v") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, size)
    if not wr.isOpened():
        raise RuntimeError(f"cv2.VideoWriter cannot write {path} with {fourcc}")
    for img in frames(n, size):
        wr.write(img)
    wr.release()
    return path


def write_pngs(folder: Path, n: int, size: tuple[int, int] = (W, H)) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i, img in enumerate(frames(n, size)):
        cv2.imwrite(str(folder / f"{i:04d}.png"), img)
    return folder


def camera(
    cid: str, source: str, size: tuple[int, int] = (W, H), x: float = 0.0, **over: Any
) -> dict[str, Any]:
    """An inline [[cameras]] entry looking down +z from (x, 0, -2)."""
    w, h = size
    entry: dict[str, Any] = {
        "id": cid,
        "source": source,
        "K": [[60.0, 0.0, (w - 1) / 2], [0.0, 60.0, (h - 1) / 2], [0.0, 0.0, 1.0]],
        "dist": [0.0] * 5,
        "R": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "t": [-x, 0.0, 2.0],
        "width": w,
        "height": h,
    }
    entry.update(over)
    return entry


def write_session(folder: Path, data: dict[str, Any]) -> Path:
    """Write `data` as folder/session.toml (a small TOML writer: scalars, lists, tables, [[cameras]])."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = [f"{k} = {_value(v)}" for k, v in data.items() if not isinstance(v, dict) and _is_plain(v)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]", *(f"{kk} = {_value(vv)}" for kk, vv in v.items())]
        elif isinstance(v, list) and not _is_plain(v):
            for entry in v:
                lines += ["", f"[[{k}]]", *(f"{kk} = {_value(vv)}" for kk, vv in entry.items())]
    path = folder / "session.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _is_plain(v: Any) -> bool:
    return not (isinstance(v, list) and v and isinstance(v[0], dict))


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def exact_actor_masks(cameras: dict[str, Any], scenario: str, t: float, seed: int = 0) -> tuple[dict, Any]:
    """Per camera (keyed as `cameras`, at their size), the pixels where the rendered actors of `scenario`
    at time `t` (seconds) are nearer than the room: the exact silhouettes, by ray casting on the scene's
    meshes. Returns the bool masks and the actors' open3d RaycastingScene (distances to their surface)."""
    from edgerecon.tasks.render.scene import actors_mesh, static_mesh
    from edgerecon.tasks.render.session import _scene, cast

    actors, room = actors_mesh(scenario, t, seed), static_mesh(scenario)
    sa, sr = _scene(actors), _scene(room)
    masks = {}
    for cid, cam in cameras.items():
        vv, uu = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float64)
        masks[cid] = cast(actors, cam, uu, vv, sa).depth < cast(room, cam, uu, vv, sr).depth
    return masks, sa
