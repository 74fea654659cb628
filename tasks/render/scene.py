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
from dataclasses import dataclass, replace
from functools import cache
from typing import Any

import numpy as np
from edgerecon.tasks.render.texture import MATERIAL_INDEX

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
    """Boxes along the walls (out of the actors' way); stools to sit on in `pickup` and `walk`."""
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
    if scenario == "walk":  # the stool the walker sits down on
        items.append(("box", (0.42, 0.45, 0.42), (WALK_STOOL[0], 0.225, WALK_STOOL[1]), 0.0, "furniture_c"))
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
    """Leg and arm swing for a walker who has covered `distance` metres (stride 1.1 m), its amplitude
    proportional to the speed (speed_frac = speed / 0.9 m/s, capped at 1): a walker who stops stands
    on straight legs."""
    ph = 2.0 * np.pi * distance / 1.1 + phase0
    amp = np.radians(26.0) * float(np.clip(speed_frac, 0.0, 1.0))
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


# ---------------------------------------------------------------- scripted courses (walk, handshake)
# A course is a cycle of timed steps (stand, walk to a point, turn, sit down, rise, ...) from which
# the state of a person at any time t is computed in closed form, so the motion is a function of t
# only and any frame rate samples the same motion. Speeds follow a smooth trapezoid (sin^2 ramps):
# a person starts and stops without jerks. Seen from the rig (~3.5-4.5 m at 25 fps) a textured
# person walking across the view at 0.5 m/s already changes ~0.02 of the pixels frame to frame, so
# the courses walk mostly in depth (diagonally) at 0.5-0.75 m/s, with pauses: the difference scores
# stay mostly under ~0.012 against the previous frame, like the paper's captures, with faster and
# slower phases.
_STEP_SPEED = 0.9  # m/s at which the gait reaches its full amplitude
_SIT_HIP = np.radians(88.0)  # hip and knee angle seated
_THIGH, _SHIN, _FOOT = 0.45, 0.43, 0.04  # leg segment lengths and the sole's height (actor_mesh)
_REACH_SHOULDER, _REACH_ELBOW = np.radians(50.0), np.radians(35.0)  # the right arm held out to shake


@dataclass(frozen=True)
class _State:
    """A person's course state: root on the floor at (x, z), heading, walked distance (drives the
    gait), current speed (m/s), sitting phase (0 standing .. 1 seated) and reach of the right arm."""

    x: float
    z: float
    heading: float
    dist: float = 0.0
    speed: float = 0.0
    sit: float = 0.0
    reach: float = 0.0


def _smoothstep(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * (3.0 - 2.0 * u)


def _trapezoid(tau: float, duration: float, length: float, ramp: float) -> tuple[float, float]:
    """Distance covered and speed at tau of a move of `length` over `duration`, accelerating and
    decelerating over `ramp` seconds each with a sin^2 speed profile."""
    ramp = min(ramp, duration / 2.0)
    vmax = length / (duration - ramp)
    tau = min(max(tau, 0.0), duration)
    w = np.pi / (2.0 * ramp)

    def ramp_dist(x: float) -> float:  # integral of vmax sin^2(w x) from 0 to x
        return vmax * (x / 2.0 - np.sin(2.0 * w * x) / (4.0 * w))

    if tau < ramp:
        return float(ramp_dist(tau)), float(vmax * np.sin(w * tau) ** 2)
    if tau <= duration - ramp:
        return float(vmax * ramp / 2.0 + vmax * (tau - ramp)), float(vmax)
    rest = duration - tau
    return float(length - ramp_dist(rest)), float(vmax * np.sin(w * rest) ** 2)


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2.0 * np.pi) - np.pi)


def _step(state: _State, kind: str, tau: float, duration: float, arg: Any) -> _State:
    """The state `tau` seconds into a step that starts in `state` (tau in [0, duration])."""
    u = tau / duration
    if kind == "stand":
        return replace(state, speed=0.0)
    if kind == "walk":  # arg: (x, z) to walk to in a straight line, facing it
        dx, dz = arg[0] - state.x, arg[1] - state.z
        length = float(np.hypot(dx, dz))
        covered, speed = _trapezoid(tau, duration, length, min(0.6, duration / 2.0))
        f = covered / length if length > 0 else 0.0
        return replace(state, x=state.x + f * dx, z=state.z + f * dz, dist=state.dist + covered, speed=speed)
    if kind == "curve":  # arg: (control point, end point) of a quadratic Bezier, facing along it
        p0 = np.array([state.x, state.z])
        c, p1 = np.asarray(arg[0], dtype=float), np.asarray(arg[1], dtype=float)
        grid = np.linspace(0.0, 1.0, 129)[:, None]
        pts = (1 - grid) ** 2 * p0 + 2 * grid * (1 - grid) * c + grid**2 * p1
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        covered, speed = _trapezoid(tau, duration, float(arc[-1]), min(0.6, duration / 2.0))
        g = float(np.interp(covered, arc, grid[:, 0]))
        pos = (1 - g) ** 2 * p0 + 2 * g * (1 - g) * c + g**2 * p1
        tangent = 2 * (1 - g) * (c - p0) + 2 * g * (p1 - c)
        heading = float(np.arctan2(-tangent[1], tangent[0]))
        return replace(
            state,
            x=float(pos[0]),
            z=float(pos[1]),
            heading=state.heading + _wrap(heading - state.heading),
            dist=state.dist + covered,
            speed=speed,
        )
    if kind == "turn":  # arg: heading to turn to (the short way round), small steps while turning
        delta = _wrap(arg - state.heading)
        k = _smoothstep(u)
        return replace(state, heading=state.heading + k * delta, dist=state.dist + 0.25 * abs(delta) * k)
    if kind == "sit":  # arg: +1 sits down, -1 rises
        k = _smoothstep(u)
        return replace(state, sit=k if arg > 0 else 1.0 - k)
    if kind == "reach":  # arg: +1 raises the right hand, -1 lowers it
        k = _smoothstep(u)
        return replace(state, reach=k if arg > 0 else 1.0 - k)
    raise ValueError(f"unknown course step {kind!r}")


def _course_state(t: float, start: _State, steps: list[tuple[str, float, Any]]) -> tuple[_State, str, float]:
    """The state at time t of a cycle of steps (kind, seconds, argument) from `start`; the cycle repeats
    (it must end where it starts). Also returns the current step's kind and the time into it."""
    total = sum(d for _, d, _ in steps)
    t = float(t) % total
    state = start
    for kind, duration, arg in steps:
        if duration <= 0.0:
            continue
        if t < duration:
            return _step(state, kind, t, duration, arg), kind, t
        state = replace(_step(state, kind, duration, duration, arg), speed=0.0)
        t -= duration
    return state, steps[-1][0], steps[-1][1]


def _course_pose(state: _State, t: float, m: Motion, phase0: float) -> Pose:
    """The body pose of a course state: gait from the walked distance and speed; sitting bends hips and
    knees together (the shins stay vertical, the feet planted) while the pelvis moves back over the
    seat; a slow nod and an arm at rest keep a still person from being perfectly static."""
    g = _gait(state.dist, state.speed / _STEP_SPEED, phase0)
    hip = _SIT_HIP * state.sit
    back = _THIGH * float(np.sin(hip))  # the pelvis moves this far back as the thighs rise
    fx, fz = float(np.cos(state.heading)), -float(np.sin(state.heading))  # facing direction
    pelvis = _THIGH * float(np.cos(hip)) + _SHIN + _FOOT
    lean = np.radians(32.0) * float(np.sin(np.pi * state.sit)) + np.radians(6.0) * state.sit
    breathe = np.radians(1.5) * float(np.sin(2.0 * np.pi * t / 3.7 + phase0))
    sh = [g["shoulder"][0] + state.sit * np.radians(25.0), g["shoulder"][1] + state.sit * np.radians(25.0)]
    el = [g["elbow"][0] + state.sit * 0.6, g["elbow"][1] + state.sit * 0.6]
    if state.reach > 0.0:
        shake = np.radians(7.0) * float(np.sin(2.0 * np.pi * 2.0 * t)) * _smoothstep(2.0 * state.reach - 1.0)
        sh[1] = (1.0 - state.reach) * sh[1] + state.reach * (_REACH_SHOULDER + shake)
        el[1] = (1.0 - state.reach) * el[1] + state.reach * _REACH_ELBOW
    return Pose(
        x=state.x - back * fx,
        z=state.z - back * fz,
        heading=state.heading,
        pelvis=pelvis,
        lean=float(lean + breathe * (1.0 - state.sit) * 0.5),
        hip=(g["hip"][0] + hip, g["hip"][1] + hip),
        knee=(g["knee"][0] + hip, g["knee"][1] + hip),
        shoulder=(float(sh[0]), float(sh[1])),
        elbow=(float(el[0]), float(el[1])),
        nod=float(np.radians(5.0) * np.sin(2.0 * np.pi * t / 5.3 + phase0) + breathe),
    )


# Walk (paper: a person walks across the room, slowly, then sits down on a chair): from the middle the
# person walks diagonally to the back of the room (~0.75 m at up to ~0.5 m/s), turns towards the
# cameras, sits down on the stool, stays seated, rises, walks back and turns round; a ~14 s cycle.
WALK_STOOL = (-0.4, -1.1)  # (x, z) of the stool's centre (static furniture of `walk`)
_SIT_HEADING = np.radians(-45.0)  # seated facing the cameras' left half (a 113 degree turn to sit)
_WALK_HEADING = np.radians(68.0)  # walking away from the cameras, to the right


def _walk_course(m: Motion) -> tuple[_State, list[tuple[str, float, Any]]]:
    seat_x, seat_z = WALK_STOOL
    # Standing in front of the stool, the feet are a thigh length ahead of the seated pelvis.
    bx, bz = seat_x + _THIGH * np.cos(_SIT_HEADING), seat_z - _THIGH * np.sin(_SIT_HEADING)
    length = 0.75 + m.start
    ax, az = bx - length * np.cos(_WALK_HEADING), bz + length * np.sin(_WALK_HEADING)
    sp = m.speed
    steps: list[tuple[str, float, Any]] = [
        ("stand", 0.2 / sp, None),
        ("walk", 2.2 / sp, (bx, bz)),
        ("turn", 1.4 / sp, _SIT_HEADING),
        ("sit", 1.2 / sp, +1),
        ("stand", 2.4 / sp, None),  # seated: only a nod and breathing
        ("sit", 1.2 / sp, -1),
        ("turn", 1.5 / sp, np.pi - _WALK_HEADING),
        ("walk", 2.2 / sp, (ax, az)),
        ("turn", 1.5 / sp, _WALK_HEADING),
        ("stand", 0.7 / sp, None),
    ]
    return _State(ax, az, float(_WALK_HEADING)), steps


def _walk_poses(t: float, m: Motion) -> list[tuple[Pose, str, str]]:
    start, steps = _walk_course(m)
    state, _, _ = _course_state(t, start, steps)
    return [(_course_pose(state, t, m, m.phase), "shirt", "trousers")]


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


# Handshake: two people stand at the back left and back right, walk forward to the middle one after
# the other (~0.5 m at up to ~0.45 m/s), turn a little to each other (they meet at an angle, half
# facing the cameras: a small turn, little pixel change), shake right hands, let go, turn round, walk
# back (part) and turn to face forward again; a ~12 s cycle.
_MEET_Z = -0.1  # depth of the point where the right hands meet
_APPROACH = np.radians(65.0)  # approach direction from the x axis, towards the cameras
_FACE = np.radians(40.0)  # at the handshake each faces this far from +-x towards the cameras


def _handshake_course(k: int, m: Motion) -> tuple[_State, list[tuple[str, float, Any]]]:
    side = (-1.0, 1.0)[k]  # the left person (k = 0), the right one (k = 1)
    face = -_FACE if k == 0 else -np.pi + _FACE
    # Stand where the right hand, reaching out, is at the meeting point.
    reach = Pose(x=0.0, z=0.0, heading=face, shoulder=(0.0, _REACH_SHOULDER), elbow=(0.25, _REACH_ELBOW))
    hand = hand_position(reach, 1)
    ex, ez = -hand[0], _MEET_Z + 0.3 * m.lateral - hand[2]
    length = 0.5 + 0.4 * m.start
    dx, dz = -side * np.cos(_APPROACH), np.sin(_APPROACH)  # walking direction of the approach
    sx, sz = ex - length * dx, ez - length * dz
    walk_h = float(np.arctan2(-dz, dx))
    sp = m.speed
    delay = 0.8 * k / sp  # the right person sets off when the left one is halfway ...
    steps: list[tuple[str, float, Any]] = [
        ("stand", 0.2 / sp + delay, None),
        ("walk", 1.9 / sp, (ex, ez)),
        ("turn", 0.7 / sp, face),
        ("stand", 0.9 / sp - delay, None),  # ... and both are in place together
        ("reach", 0.5 / sp, +1),
        ("stand", 1.4 / sp, None),  # shaking
        ("reach", 0.5 / sp, -1),
        ("turn", 1.3 / sp, walk_h + np.pi),
        ("walk", 1.9 / sp, (sx, sz)),
        ("turn", 1.3 / sp, walk_h),
        ("stand", 1.0 / sp, None),
    ]
    return _State(float(sx), float(sz), walk_h), steps


def _handshake_poses(t: float, m: Motion) -> list[tuple[Pose, str, str]]:
    """Two people approach from both sides, meet near the centre, shake right hands and part."""
    out = []
    for k in range(2):
        start, steps = _handshake_course(k, m)
        state, _, _ = _course_state(t, start, steps)
        pose = _course_pose(state, t, m, m.phase + k * 1.7)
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
