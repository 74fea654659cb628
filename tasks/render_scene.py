"""Geometry of the demo scenes: a static, furnished room and articulated actors whose pose is a
function of time t (seconds), so a different frame rate samples the same motion.

World frame: metres, x to the right (as the cameras see it), y up, z towards the cameras; the floor is
y = 0 and the action area is centred on the origin. Every mesh carries, besides its posed vertices,
its *rest* vertices (world coordinates for the room, part-local ones for an actor's limb) and a
material per triangle: the renderer textures a hit point by its rest position, so texture moves with
the actor.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np

from .render_texture import MATERIAL_INDEX

SCENARIOS = ("pickup", "walk", "handshake")

ROOM_MIN = np.array([-3.6, 0.0, -2.6])
ROOM_MAX = np.array([3.6, 2.8, 5.2])
ACTION_CENTRE = np.array([0.0, 0.9, 0.0])


@dataclass(frozen=True)
class MeshSet:
    """Triangles ready for ray casting: posed vertices (V, 3), rest vertices (V, 3), triangles (M, 3)
    and a material id per triangle (M,)."""

    vertices: np.ndarray
    rest: np.ndarray
    triangles: np.ndarray
    material: np.ndarray

    @staticmethod
    def merge(parts: list[MeshSet]) -> MeshSet:
        if not parts:
            raise ValueError("cannot merge an empty list of meshes")
        offsets = np.cumsum([0] + [p.vertices.shape[0] for p in parts[:-1]])
        return MeshSet(
            vertices=np.concatenate([p.vertices for p in parts]).astype(np.float64),
            rest=np.concatenate([p.rest for p in parts]).astype(np.float64),
            triangles=np.concatenate([p.triangles + o for p, o in zip(parts, offsets, strict=True)]).astype(
                np.uint32
            ),
            material=np.concatenate([p.material for p in parts]).astype(np.int32),
        )


# ---------------------------------------------------------------- primitives (local frames)
@cache
def _unit_box() -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 1.0)
    return np.asarray(m.vertices) - 0.5, np.asarray(m.triangles)


@cache
def _unit_sphere() -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=12)
    return np.asarray(m.vertices), np.asarray(m.triangles)


@cache
def _unit_cylinder() -> tuple[np.ndarray, np.ndarray]:
    """Radius 1 along -y from y = 0 to y = -1 (a limb hanging from its joint)."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_cylinder(radius=1.0, height=1.0, resolution=14, split=1)
    v = np.asarray(m.vertices)  # along z, centred
    return np.stack([v[:, 0], -(v[:, 2] + 0.5), v[:, 1]], axis=1), np.asarray(m.triangles)


def _shape(
    kind: str, size: tuple[float, float, float], centre: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    verts, tris = {"box": _unit_box, "sphere": _unit_sphere, "cylinder": _unit_cylinder}[kind]()
    return verts * np.asarray(size) + np.asarray(centre), tris


def _mesh(verts: np.ndarray, tris: np.ndarray, material: str, transform: np.ndarray | None = None) -> MeshSet:
    posed = verts if transform is None else verts @ transform[:3, :3].T + transform[:3, 3]
    mat = np.full(tris.shape[0], MATERIAL_INDEX[material], dtype=np.int32)
    return MeshSet(posed, verts.copy(), tris, mat)


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _trans(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


# ---------------------------------------------------------------- the static room
def _room() -> list[MeshSet]:
    """Six inward-facing walls as big quads, textured in world coordinates."""
    x0, y0, z0 = ROOM_MIN
    x1, y1, z1 = ROOM_MAX
    quads = {
        "floor": [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],
        "ceiling": [(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)],
        "back_wall": [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)],
        "front_wall": [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
        "left_wall": [(x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1)],
        "right_wall": [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],
    }
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    return [_mesh(np.array(q, dtype=np.float64), tris, name) for name, q in quads.items()]


def _furniture(scenario: str) -> list[MeshSet]:
    """Boxes along the walls (out of the actors' way); a stool for the seated person in `pickup`."""
    items = [
        ("box", (0.9, 0.8, 0.7), (-2.6, 0.4, -1.9), 0.0, "furniture_a"),
        ("box", (0.5, 0.4, 0.5), (-2.5, 1.0, -1.9), 0.35, "furniture_c"),
        ("box", (0.8, 1.6, 0.5), (2.5, 0.8, -2.2), -0.15, "furniture_b"),
        ("box", (1.2, 0.75, 0.6), (-2.8, 0.375, 1.6), 0.5, "furniture_b"),
        ("box", (0.6, 0.5, 0.6), (2.8, 0.25, 1.2), 0.2, "furniture_a"),
        ("cylinder", (0.18, 2.8, 0.18), (1.2, 2.8, -2.2), 0.0, "furniture_c"),
        ("box", (1.6, 0.9, 0.08), (-0.4, 1.5, -2.55), 0.0, "furniture_a"),  # a board on the back wall
    ]
    if scenario == "pickup":
        items.append(("box", (0.42, 0.45, 0.42), (-0.12, 0.225, 0.0), 0.0, "furniture_c"))
    out = []
    for kind, size, centre, yaw, mat in items:
        v, t = _shape(kind, size, (0.0, 0.0, 0.0))
        m = _trans(*centre) @ _rot_y(yaw)
        posed = v @ m[:3, :3].T + m[:3, 3]
        out.append(MeshSet(posed, posed.copy(), t, np.full(t.shape[0], MATERIAL_INDEX[mat], np.int32)))
    return out


@cache
def _static_cached(scenario: str) -> MeshSet:
    return MeshSet.merge(_room() + _furniture(scenario))


# ---------------------------------------------------------------- articulated actors
@dataclass(frozen=True)
class Pose:
    """Root on the floor at (x, z) facing `heading` (radians about +y; 0 faces +x), pelvis height,
    forward lean of the torso, and per side (left, right) hip/knee/shoulder/elbow angles in radians
    (positive swings a limb forward)."""

    x: float
    z: float
    heading: float
    pelvis: float = 0.92
    lean: float = 0.0
    hip: tuple[float, float] = (0.0, 0.0)
    knee: tuple[float, float] = (0.0, 0.0)
    shoulder: tuple[float, float] = (0.0, 0.0)
    elbow: tuple[float, float] = (0.0, 0.0)
    nod: float = 0.0


def actor_mesh(pose: Pose, shirt: str = "shirt", trousers: str = "trousers") -> MeshSet:
    """The posed triangle mesh of one person: torso box, head sphere, two-segment arms and legs."""
    parts: list[MeshSet] = []
    root = _trans(pose.x, 0.0, pose.z) @ _rot_y(pose.heading)
    hips = root @ _trans(0.0, pose.pelvis, 0.0)
    torso = hips @ _rot_z(-pose.lean)
    parts.append(_mesh(*_shape("box", (0.22, 0.58, 0.38), (0.0, 0.29, 0.0)), shirt, torso))
    neck = torso @ _trans(0.0, 0.60, 0.0) @ _rot_z(-pose.nod)
    parts.append(_mesh(*_shape("sphere", (0.1, 0.12, 0.1), (0.02, 0.11, 0.0)), "skin", neck))
    for side, lat in enumerate((-1.0, 1.0)):  # local +z is the actor's right
        thigh = hips @ _trans(0.0, 0.0, 0.1 * lat) @ _rot_z(pose.hip[side])
        parts.append(_mesh(*_shape("cylinder", (0.075, 0.45, 0.075), (0, 0, 0)), trousers, thigh))
        shin = thigh @ _trans(0.0, -0.45, 0.0) @ _rot_z(-pose.knee[side])
        parts.append(_mesh(*_shape("cylinder", (0.06, 0.43, 0.06), (0, 0, 0)), trousers, shin))
        parts.append(_mesh(*_shape("box", (0.24, 0.06, 0.1), (0.06, -0.46, 0.0)), "furniture_b", shin))
        upper = torso @ _trans(0.0, 0.54, 0.24 * lat) @ _rot_z(pose.shoulder[side])
        parts.append(_mesh(*_shape("cylinder", (0.05, 0.29, 0.05), (0, 0, 0)), shirt, upper))
        fore = upper @ _trans(0.0, -0.29, 0.0) @ _rot_z(pose.elbow[side])
        parts.append(_mesh(*_shape("cylinder", (0.042, 0.26, 0.042), (0, 0, 0)), "skin", fore))
        parts.append(_mesh(*_shape("sphere", (0.05, 0.05, 0.05), (0.0, -0.3, 0.0)), "skin", fore))
    # Decorrelate the texture of parts that share a material (both legs, both arms).
    for i, p in enumerate(parts):
        p.rest[:] += 3.1 * i
    return MeshSet.merge(parts)


def hand_position(pose: Pose, side: int) -> np.ndarray:
    """World position of a hand's centre (side 0 = left, 1 = right)."""
    lat = (-1.0, 1.0)[side]
    m = (
        _trans(pose.x, 0.0, pose.z)
        @ _rot_y(pose.heading)
        @ _trans(0.0, pose.pelvis, 0.0)
        @ _rot_z(-pose.lean)
        @ _trans(0.0, 0.54, 0.24 * lat)
        @ _rot_z(pose.shoulder[side])
        @ _trans(0.0, -0.29, 0.0)
        @ _rot_z(pose.elbow[side])
    )
    return (m @ np.array([0.0, -0.3, 0.0, 1.0]))[:3]


def _gait(distance: float, speed_frac: float, phase0: float) -> dict[str, Any]:
    """Leg and arm swing for a walker who has covered `distance` metres (stride 1.3 m)."""
    ph = 2.0 * np.pi * distance / 1.3 + phase0
    amp = np.radians(28.0) * np.clip(speed_frac, 0.15, 1.0)
    s = float(np.sin(ph))
    knee = (
        amp * max(0.0, float(np.sin(ph + 1.2))) * 1.4,
        amp * max(0.0, float(np.sin(ph + 1.2 + np.pi))) * 1.4,
    )
    return {
        "hip": (amp * s, -amp * s),
        "knee": knee,
        "shoulder": (-0.7 * amp * s, 0.7 * amp * s),
        "elbow": (0.25, 0.25),
    }


@dataclass(frozen=True)
class Motion:
    """Seeded variations of a scenario's motion."""

    speed: float
    lateral: float
    phase: float
    start: float

    @classmethod
    def from_seed(cls, seed: int) -> Motion:
        rng = np.random.default_rng([seed, 0x3A11])
        return cls(
            speed=float(rng.uniform(0.9, 1.1)),
            lateral=float(rng.uniform(-0.15, 0.15)),
            phase=float(rng.uniform(0.0, 2 * np.pi)),
            start=float(rng.uniform(-0.15, 0.15)),
        )


_SLOW_X = -0.6  # where the walker slows down: about 1 s in, so the default 1.6 s clip holds both paces


def _walk_state(t: float, m: Motion) -> tuple[float, float, float, float]:
    """Walk: crosses the room along x, slowing to a quarter of its speed near the centre (paper's
    Walk, where the person slows down), bouncing back at the walls. Integrates dx/dt = v(x) with a
    fixed 2 ms step so the state depends on t only. Returns (x, heading, speed fraction, distance)."""
    v0, lo, hi = 1.6 * m.speed, -2.5, 2.5
    x, direction, dt, elapsed, dist, frac = -2.3 + m.start, 1.0, 0.002, 0.0, 0.0, 1.0
    while elapsed < t:
        step = min(dt, t - elapsed)
        frac = 1.0 - 0.75 * float(np.exp(-(((x - _SLOW_X) / 0.45) ** 2)))
        x += direction * v0 * frac * step
        dist += v0 * frac * step
        if x > hi or x < lo:
            direction = -direction
            x = float(np.clip(x, lo, hi))
        elapsed += step
    return x, (0.0 if direction > 0 else float(np.pi)), frac, dist


def _walk_poses(t: float, m: Motion) -> list[tuple[Pose, str, str]]:
    x, heading, frac, dist = _walk_state(t, m)
    g = _gait(dist, frac, m.phase)
    return [(Pose(x=x, z=0.2 + m.lateral, heading=heading, **g), "shirt", "trousers")]


def _pickup_pose(ph: float, t: float, m: Motion) -> Pose:
    """Seated pose bent forward by ph in [0, 1]; at ph = 1 the right hand hangs just above the floor."""
    lean = np.radians(60.0) * ph
    return Pose(
        x=-0.12,
        z=0.0,
        heading=0.0,
        pelvis=0.47,
        lean=float(lean),
        hip=(np.radians(88.0), np.radians(88.0)),
        knee=(np.radians(88.0), np.radians(88.0)),
        # The arms keep their world direction while the torso leans: shoulder angle follows the lean.
        shoulder=(
            float(np.radians(15.0) + 0.8 * lean),
            float(np.radians(15.0) * (1 - ph) + (lean + np.radians(5.0)) * ph),
        ),
        elbow=(float(np.radians(55.0) * (1 - 0.5 * ph)), float(np.radians(55.0) * (1 - ph))),
        nod=float(np.radians(12.0) * np.sin(2.0 * np.pi * t / (4.0 / m.speed) + m.phase)),
    )


def _pickup_poses(t: float, m: Motion) -> list[tuple[Pose, str, str]]:
    """Seated on the stool, the person bends forward to pick an object off the floor (4 s cycle),
    straightens up holding it, puts it back on the next bend: little motion."""
    cycle = 4.0 / m.speed
    ph = 0.5 * (1.0 - np.cos(2.0 * np.pi * t / cycle))  # 0 upright .. 1 fully bent
    return [(_pickup_pose(float(ph), t, m), "shirt", "trousers")]


def _pickup_object(t: float, m: Motion, pose: Pose) -> MeshSet:
    """The object lies on the floor where the right hand reaches at full bend; it rides in the hand
    from one full bend to the next."""
    cycle = 4.0 / m.speed
    phase = t % (2 * cycle)
    held = 0.5 * cycle <= phase < 1.5 * cycle
    grip = np.array([0.0, -0.09, 0.0])
    if held:
        centre = hand_position(pose, 1) + grip
    else:
        centre = hand_position(_pickup_pose(1.0, 0.5 * cycle, m), 1) + grip
    v, tris = _shape("box", (0.16, 0.12, 0.12), (0.0, 0.0, 0.0))
    return MeshSet(
        v + centre, v.copy() + 40.0, tris, np.full(tris.shape[0], MATERIAL_INDEX["object"], np.int32)
    )


def _handshake_poses(t: float, m: Motion) -> list[tuple[Pose, str, str]]:
    """Two people walk in from both sides, decelerate, meet near the centre and shake right hands."""
    arrive = 1.3 / m.speed  # they meet within the default 1.6 s clip (40 frames at 25 fps)
    out = []
    for k, (x0, x_end, heading, z) in enumerate(((-1.65, -0.5, 0.0, -0.24), (1.65, 0.5, np.pi, 0.24))):
        u = min(t / arrive, 1.0)
        x = x_end + (x0 - x_end) * (1.0 - u) ** 2  # speed falls linearly to zero on arrival
        dist = abs(x - x0)
        g = _gait(dist, 1.0 - u, m.phase + k * 1.7)
        reach = float(np.clip((t - 0.6 * arrive) / (0.4 * arrive), 0.0, 1.0))
        shake = np.radians(8.0) * np.sin(2 * np.pi * 2.5 * (t - arrive)) if t > arrive else 0.0
        sh = list(g["shoulder"])
        el = list(g["elbow"])
        sh[1] = (1 - reach) * sh[1] + reach * (np.radians(50.0) + shake)
        el[1] = (1 - reach) * el[1] + reach * np.radians(35.0)
        g = {**g, "shoulder": (sh[0], sh[1]), "elbow": (el[0], el[1])}
        pose = Pose(x=x, z=z + 0.3 * m.lateral, heading=heading, **g)
        out.append((pose, ("shirt", "shirt_b")[k], ("trousers", "trousers_b")[k]))
    return out


_POSES: dict[str, Callable[[float, Motion], list[tuple[Pose, str, str]]]] = {
    "pickup": _pickup_poses,
    "walk": _walk_poses,
    "handshake": _handshake_poses,
}


def check_scenario(scenario: str) -> None:
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; valid scenarios are {', '.join(SCENARIOS)}")


def static_mesh(scenario: str) -> MeshSet:
    """The room and its furniture (the same at every time)."""
    check_scenario(scenario)
    return _static_cached(scenario)


def actors_mesh(scenario: str, t: float, seed: int) -> MeshSet:
    """Everything that moves, posed at time t seconds, for the motion variation of `seed`."""
    check_scenario(scenario)
    m = Motion.from_seed(seed)
    poses = _POSES[scenario](t, m)
    parts = [actor_mesh(p, shirt, trousers) for p, shirt, trousers in poses]
    if scenario == "pickup":
        parts.append(_pickup_object(t, m, poses[0][0]))
    return MeshSet.merge(parts)
