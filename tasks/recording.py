"""A rerun recording of a session's output folder, for the browser viewer (issue 11).

One timeline, ``timestamp`` (the capture's frame index; ``capture_time`` beside it in seconds), holds:
every camera as a pinhole with its pose and a downscaled frame (``world/cameras/<id>``), each
reconstructed task's cloud voxel-downsampled to a point budget under ``world/cloud``, a marker for each
skipped or failed task (the cloud that stands for it stays on screen, labelled, and a line in
``log/tasks``: INFO for a skipped task, WARN only for what needs attention: a failed task, a worker
death, A out of reach), and the controller's series from ``report.json`` (``controller/*``,
``quality/*``, ``servers/*``), also on an ``epoch`` timeline.

Where the task record splits its cloud (split mode: the task's foreground first, then the cached static
background, ``details.background.points`` of them; `tasks.cloud_parts`), the people stand out: each
person is its own entity ``world/cloud/people/<k>`` in true colours and drawn larger, with a box in its
own colour, over the background ``world/cloud/background`` dimmed (hidden in the "people" tab, or with
its eye in the scene's entity list). The people are told apart by the masks that separate them (the
moving person's hull and the still people's, carved apart: ``details.hull`` and ``details.still_hull``)
and, within each, by 3D connected components. A cloud that is not split is ``world/cloud/scene``.

``RecordingBuilder.poll()`` logs only what is new in OUT since its last call, so the same code serves a
finished session (``build_recording``) and a running one (``follow``). The recording goes to
``OUT/viewer/session.rrd`` (rewritten atomically after every poll that logged something, and once more
after the last poll) and, when a gRPC address is given, to a running viewer as it is logged. ``follow``
wakes on OUT's changes (``tasks.watch.FolderWatch``: watchfiles, polling as its fallback).
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from edgerecon.tasks.atomic import write_bytes_atomic, write_json_atomic
from edgerecon.tasks.capture import live as _live  # noqa: F401 (registers the opener of live views: a live run's session_path)
from edgerecon.tasks.cloud_parts import CloudParts, read_cloud, split_cloud

logger = logging.getLogger(__name__)

RECORDING_NAME = "session.rrd"
TIMELINE = "timestamp"
CLOUD = "world/cloud"
BACKGROUND = f"{CLOUD}/background"  # the static background of a split cloud, dimmed
PEOPLE = f"{CLOUD}/people"  # one entity per person of a split cloud
SCENE = f"{CLOUD}/scene"  # a cloud the record does not split
RADII = {"background": -1.0, "people": -3.0, "scene": -1.5}  # negative: UI points, whatever the zoom
# each person's box colour, in turn (matplotlib's tab10)
PERSON_COLOURS = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
)
MIN_POLL_S = 0.5  # follow: at most two looks at OUT a second, however often a running task writes
TASK_LOG = "log/tasks"
LATENCY = "live/model_age_s"  # per reconstructed task of a live run: published_s - last_arrival_s


@dataclass(frozen=True)
class RecordingOptions:
    """What goes into the recording: ``max_points`` per cloud (a tablet browser draws 200k smoothly),
    ``frame_width`` of the camera images (px; frames are never upscaled), their ``jpeg_quality``."""

    max_points: int = 200_000
    frame_width: int = 320
    jpeg_quality: int = 80

    def __post_init__(self) -> None:
        if self.max_points < 1:
            raise ValueError(f"{self.max_points=} but expected at least 1")
        if self.frame_width < 16:
            raise ValueError(f"{self.frame_width=} but expected at least 16 px")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"{self.jpeg_quality=} but expected 1..100")


@dataclass
class RecordingSummary:
    """What has been logged so far: per timestamp the cloud (its r, points shown, points in the file),
    the stale timestamps and the timestamp that stands for each, the cameras and the epochs."""

    path: Path
    clouds: dict[int, dict[str, Any]] = field(default_factory=dict)
    stale: dict[int, int | None] = field(default_factory=dict)
    cameras: list[str] = field(default_factory=list)
    frames: set[int] = field(default_factory=set)
    epochs: set[int] = field(default_factory=set)
    complete: bool = False
    ended: str | None = None  # the report's "ended": "completed", "cancelled"; None while it runs
    people: dict[int, int] = field(default_factory=dict)  # per timestamp with a split cloud: its people

    @property
    def over(self) -> bool:
        """Whether the run wrote its last report (complete, or ended otherwise: cancelled)."""
        return self.complete or self.ended is not None


def recording_path(out_dir: str | Path) -> Path:
    return Path(out_dir) / "viewer" / RECORDING_NAME


def _mtime_ns(path: Path) -> int:
    try:
        return path.stat().st_mtime_ns
    except FileNotFoundError:  # replaced between listing and reading (a task re-run with overwrite)
        return -1


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return dict(json.loads(path.read_text()))
    except FileNotFoundError:
        return None
    except (json.JSONDecodeError, OSError) as exc:  # a record written without the atomic helper
        logger.warning("skipping %s for now: %s", path, exc)
        return None


class RecordingBuilder:
    """Logs OUT into one rerun recording, a poll at a time. ``grpc_url`` (``rerun+http://H:P/proxy``)
    streams to a running viewer as well; ``session`` overrides the manifest path the report names;
    ``newer_than_ns`` ignores a report.json last written before then (an earlier run's, in an OUT that
    a new run is about to resume)."""

    def __init__(
        self,
        out_dir: str | Path,
        options: RecordingOptions | None = None,
        *,
        grpc_url: str | None = None,
        session: str | Path | None = None,
        newer_than_ns: int | None = None,
    ) -> None:
        import rerun as rr

        self.out = Path(out_dir)
        self.options = options or RecordingOptions()
        self.target = recording_path(self.out)
        self.target.parent.mkdir(parents=True, exist_ok=True)
        fd, journal = tempfile.mkstemp(
            prefix=f".{RECORDING_NAME}.", suffix=".journal", dir=self.target.parent
        )
        os.close(fd)
        self.journal = Path(journal)
        self.summary = RecordingSummary(path=self.target)
        self._session_path = None if session is None else Path(session)
        self._sess: Any = None
        self._named = False
        self._logged: set[tuple[int, str]] = set()  # (epoch, series) already on the timeline
        self._closed = False
        self._newer_than_ns = newer_than_ns
        self._report_mtime_ns: int | None = None  # of the report last read
        self._people_logged = 0  # person entities on the timeline (the ones past a cloud's count cleared)
        self._main: dict[int, str] = {}  # per logged timestamp, the entity its bulk went to (the stale label)
        self._warned: set[str] = set()  # the attention lines logged already
        self.rr = rr
        self.rec = rr.RecordingStream(
            "edgerecon", recording_id=f"edgerecon:{self.out.resolve()}", send_properties=False
        )
        self.rec.set_log_time_enabled(False)  # the timeline is the capture's, not the wall clock
        self.rec.set_log_tick_enabled(False)
        sinks: list[Any] = [rr.FileSink(str(self.journal))]
        if grpc_url is not None:
            sinks.append(rr.GrpcSink(grpc_url))
        self.rec.set_sinks(*sinks)

    # -- one poll ---------------------------------------------------------------------------------
    def poll(self) -> bool:
        """Log what is new in OUT; rewrite ``session.rrd`` if anything was. Returns whether it was."""
        if self._closed:
            raise RuntimeError(f"the recording of {self.out} is closed")
        rep = self.out / "report.json"
        # the report's time before its content: a report rewritten while it is read is read again at the
        # next poll, and the snapshot never claims a newer report than the one it shows
        mtime = _mtime_ns(rep)
        report: dict[str, Any] = {}
        if mtime >= 0 and (self._newer_than_ns is None or mtime >= self._newer_than_ns):
            report = _read_json(rep) or {}
        if report:
            self._report_mtime_ns = mtime
        if report.get("session") and not self._named:
            self.rec.send_recording_name(f"{report['session']}/{report.get('strategy', '')}".rstrip("/"))
            self._named = True
        new = self._log_session(report)
        tasks = self._known_tasks(report)
        new |= self._log_clouds(tasks)
        new |= self._log_epochs(report, tasks)
        new |= self._log_attention(report)
        self.summary.complete = bool(report.get("complete"))
        self.summary.ended = report.get("ended") or None
        if new:
            self._snapshot()
        return new

    def close(self) -> Path:
        """Flush, end the stream and write the final ``session.rrd``."""
        if not self._closed:
            self.rec.flush()
            self.rec.disconnect()
            self._closed = True
            self._snapshot(final=True)
            self.journal.unlink(missing_ok=True)
        return self.target

    def _snapshot(self, final: bool = False) -> None:
        if not final:
            self.rec.flush()
        write_bytes_atomic(self.target, self.journal.read_bytes())
        meta = {
            "complete": self.summary.complete,
            "ended": self.summary.ended,
            "options": asdict(self.options),
            "clouds": len(self.summary.clouds),
            "stale": len(self.summary.stale),
            "cameras": len(self.summary.cameras),
            "epochs": len(self.summary.epochs),
        }
        if self._report_mtime_ns is not None:  # the report this recording shows, read before its content
            meta["report_mtime_ns"] = self._report_mtime_ns
        write_json_atomic(self.target.with_suffix(".json"), meta)

    def _at(self, ts: int, epoch: int | None = None) -> None:
        self.rec.reset_time()
        self.rec.set_time(TIMELINE, sequence=int(ts))
        fps = getattr(self._sess, "fps", None)
        if fps:
            self.rec.set_time("capture_time", duration=int(ts) / float(fps))
        if epoch is not None:
            self.rec.set_time("epoch", sequence=int(epoch))

    # -- cameras and frames -----------------------------------------------------------------------
    def _log_session(self, report: dict[str, Any]) -> bool:
        if self._sess is not None:
            return False
        path = self._session_path or (Path(report["session_path"]) if report.get("session_path") else None)
        if path is None:
            return False
        from edgerecon.tasks.capture.session import CaptureSession
        from edgerecon.tasks.errors import SessionError

        try:
            self._sess = CaptureSession.open(path)
        except (SessionError, OSError) as exc:  # OUT copied without its capture: clouds and series only
            logger.warning("no cameras in the recording: session %s cannot be opened (%s)", path, exc)
            self._session_path, self._sess = None, False
            self.rec.send_blueprint(layout([]))
            return False
        rr = self.rr
        self.rec.log("world", _view_coordinates(rr, self._sess.cameras), static=True)
        for cam in self._sess.cameras:
            r = min(1.0, self.options.frame_width / cam.width)
            small = cam if r == 1.0 else cam.scaled(r)
            base = f"world/cameras/{cam.id}"
            self.rec.log(
                base,
                rr.Transform3D(
                    translation=cam.t, mat3x3=cam.R, relation=rr.TransformRelation.ChildFromParent
                ),
                static=True,
            )
            self.rec.log(
                f"{base}/image",
                rr.Pinhole(
                    image_from_camera=small.K,
                    resolution=[small.width, small.height],
                    image_plane_distance=0.5,
                ),
                static=True,
            )
            self.summary.cameras.append(cam.id)
        self.rec.send_blueprint(layout(self.summary.cameras))
        return True

    def _log_frames(self, ts: int) -> None:
        if not self._sess or ts in self.summary.frames or ts not in self._sess.timestamps:
            return
        import cv2

        self._at(ts)
        for cam in self._sess.cameras:
            r = min(1.0, self.options.frame_width / cam.width)
            ok, jpg = cv2.imencode(
                ".jpg", self._sess.frame(cam.id, ts, r), [cv2.IMWRITE_JPEG_QUALITY, self.options.jpeg_quality]
            )
            if not ok:
                raise ValueError(f"JPEG encoding failed for camera {cam.id} at timestamp {ts}")
            self.rec.log(
                f"world/cameras/{cam.id}/image",
                self.rr.EncodedImage(contents=jpg.tobytes(), media_type="image/jpeg"),
            )
        self.summary.frames.add(ts)

    # -- clouds -----------------------------------------------------------------------------------
    def _known_tasks(self, report: dict[str, Any]) -> dict[int, dict[str, Any]]:
        """Per timestamp the task record that the session stands by: the report's, else (a task of the
        epoch still running) the newest ``record.json`` past the last reported window. Records of
        earlier timestamps not in the report (the F(r) profile's) are not session tasks."""
        tasks = {int(t["timestamp"]): t for t in report.get("tasks", [])}
        done = max((int(e["window_last"]) for e in report.get("epochs", [])), default=-1)
        if not report:
            return tasks  # before the first epoch only profiling records exist
        for ts_dir in sorted((self.out / "tasks").glob("[0-9]" * 6)):
            ts = int(ts_dir.name)
            if ts <= done or ts in tasks:
                continue
            recs = sorted((_mtime_ns(p), p) for p in ts_dir.glob("r*/record.json"))
            rec = _read_json(recs[-1][1]) if recs else None
            if rec is not None:
                tasks[ts] = rec
        return tasks

    def _cloud_file(self, ts: int, task: dict[str, Any]) -> Path | None:
        local = self.out / "tasks" / f"{ts:06d}" / f"r{float(task['r']):.2f}" / "cloud.ply"
        if local.exists():  # OUT may have been copied: its own files before the absolute path
            return local
        cloud = task.get("cloud")
        return Path(cloud) if cloud and Path(cloud).exists() else None

    def _log_clouds(self, tasks: dict[int, dict[str, Any]]) -> bool:
        new = False
        for ts in sorted(tasks):
            task = tasks[ts]
            if task.get("status") != "ok":
                continue
            r = round(float(task["r"]), 2)
            if self.summary.clouds.get(ts, {}).get("r") == r:
                continue
            path = self._cloud_file(ts, task)
            if path is None:
                continue
            pts, cols = read_cloud(path)
            if "details" not in task:  # a report row without the record's details: the record beside it
                task = {**task, **(_read_json(path.parent / "record.json") or {})}
            parts = split_cloud(pts, cols, task, self.options.max_points)
            self._log_frames(ts)
            self._at(ts, task.get("epoch"))
            shown = self._log_parts(ts, parts)
            age = _latency(task)
            self.rec.log(
                TASK_LOG,
                self.rr.TextLog(
                    f"fresh: ts {ts} reconstructed at r={r:.2f} ({len(pts)} points, {shown} shown"
                    + (f", {len(parts.people)} people" if parts.scene is None else "")
                    + ")"
                    + ("" if age is None else f", published {age:.1f} s after its last frame arrived"),
                    level="INFO",
                ),
            )
            if age is not None:  # live capture: how old this model was when the responder could see it
                self.rec.log(LATENCY, self.rr.Scalars([age]))
            self.summary.clouds[ts] = {"r": r, "points": len(pts), "shown": shown, "path": str(path)}
            if parts.scene is None:
                self.summary.people[ts] = len(parts.people)
            new = True
        return new

    def _log_parts(self, ts: int, parts: CloudParts) -> int:
        """Log one task's cloud parts at the current time, clearing what the previous cloud had and this
        one has not (clear_unset: the stale label a skipped timestamp put on it goes too). Returns the
        number of points shown."""
        rr = self.rr
        shown = 0
        if parts.scene is not None:
            self.rec.log(SCENE, _points(rr, *parts.scene, RADII["scene"]))
            self.rec.log(BACKGROUND, rr.Clear(recursive=False))
            self._main[ts] = SCENE
            shown += len(parts.scene[0])
        else:
            self.rec.log(SCENE, rr.Clear(recursive=False))
            if parts.background is not None:
                self.rec.log(BACKGROUND, _points(rr, *parts.background, RADII["background"]))
                shown += len(parts.background[0])
            else:
                self.rec.log(BACKGROUND, rr.Clear(recursive=False))
            self._main[ts] = BACKGROUND
        for k, (xyz, rgb) in enumerate(parts.people):
            colour = PERSON_COLOURS[k % len(PERSON_COLOURS)]
            self.rec.log(f"{PEOPLE}/{k}", _points(rr, xyz, rgb, RADII["people"]))
            lo, hi = xyz.min(axis=0), xyz.max(axis=0)
            self.rec.log(
                f"{PEOPLE}/{k}/box",
                rr.Boxes3D(
                    centers=[(lo + hi) / 2],
                    half_sizes=[(hi - lo) / 2],
                    colors=[colour],
                    labels=[f"person {k + 1}"],
                ),
            )
            shown += len(xyz)
        for k in range(len(parts.people), self._people_logged):
            self.rec.log(f"{PEOPLE}/{k}", rr.Clear(recursive=True))
        self._people_logged = max(self._people_logged, len(parts.people))
        return shown

    # -- stale markers and the controller's series ------------------------------------------------
    def _log_epochs(self, report: dict[str, Any], tasks: dict[int, dict[str, Any]]) -> bool:
        new = False
        num = den = 0.0
        for e in report.get("epochs", []):
            epoch = int(e["epoch"])
            if e.get("observed_quality") is not None:  # as build_report: window-weighted running mean
                num, den = num + float(e["observed_quality"]) * int(e["window"]), den + int(e["window"])
            e.setdefault("observed_long_term_quality", num / den if den else None)
            for ts in range(int(e["window_first"]), int(e["window_last"]) + 1):
                self._log_frames(ts)
                if ts not in self.summary.clouds and ts not in self.summary.stale:
                    self._mark_stale(ts, tasks.get(ts), epoch)
                    new = True
            new |= self._log_series(e, report)
            self.summary.epochs.add(epoch)
        return new

    def _mark_stale(self, ts: int, task: dict[str, Any] | None, epoch: int) -> None:
        """A timestamp without its own cloud: the earlier cloud that stands for it gets a label, and the
        task log a line: INFO for a task the difference detector skipped (reuse is the design, Section
        4.1), WARN for one that failed or whose cloud is missing."""
        earlier = [t for t in self.summary.clouds if t < ts]
        src = max(earlier) if earlier else None
        self._at(ts, epoch)
        if task is None:
            level, text = "INFO", f"skipped: ts {ts} (no change found by the difference detector)"
            text += f"; reused cloud of ts {src}" if src is not None else "; no earlier cloud to reuse"
        else:
            if task.get("status") == "ok":
                text = f"missing: ts {ts} reconstructed, but its cloud file is missing"
            else:
                text = f"failed: ts {ts} task {task.get('status')} ({task.get('reason')})"
            level = "WARN"
            text += "; no earlier cloud stands for it" if src is None else f"; showing the cloud of ts {src}"
        if src is not None:
            self.rec.log(
                self._main.get(src, SCENE),
                self.rr.Points3D.from_fields(labels=[f"stale: from ts {src}"], show_labels=True),
            )
        self.rec.log(TASK_LOG, self.rr.TextLog(text, level=level))
        self.summary.stale[ts] = src

    def _log_attention(self, report: dict[str, Any]) -> bool:
        """WARN lines for what needs attention beyond one task: each worker death, and A out of reach
        of the profiled F(r) (``quality_reach_note``); logged once each, at the latest epoch's window."""
        lines: list[tuple[str, str]] = []
        if report.get("quality_reachable") is False:
            lines.append(("reach", f"A out of reach: {report.get('quality_reach_note') or 'see the report'}"))
        for d in report.get("worker_deaths") or []:
            what = f"worker {d.get('worker')} died (cause {d.get('cause') or 'unknown'})"
            advice = (d.get("memory") or {}).get("advice")
            key = f"death:{d.get('worker')}:{d.get('time')}"
            lines.append((key, what + (f": {advice}" if advice else "")))
        todo = [(k, t) for k, t in lines if k not in self._warned]
        if not todo:
            return False
        epochs = report.get("epochs") or []
        last = epochs[-1] if epochs else {"window_first": 0, "epoch": None}
        self._at(int(last.get("window_first") or 0), last["epoch"])
        for key, text in todo:
            self.rec.log(TASK_LOG, self.rr.TextLog(text, level="WARN"))
            self._warned.add(key)
        return True

    def _log_series(self, e: dict[str, Any], report: dict[str, Any]) -> bool:
        epoch = int(e["epoch"])
        values: dict[str, Any] = {
            "controller/d": e.get("d"),
            "controller/r": e.get("r"),
            "controller/Q": e.get("Q"),
            "quality/observed": e.get("observed_quality"),
            "quality/predicted": e.get("predicted_quality"),
            "quality/long_term": e.get("observed_long_term_quality"),
            "quality/A": report.get("A"),
        }
        for name, x in (e.get("x") or {}).items():
            values[f"controller/x/{name}"] = x
        for name, s in (e.get("server_times_s") or {}).items():
            values[f"servers/{name}/time_s"] = s
        for name, s in (e.get("predicted_server_times_s") or {}).items():
            values[f"servers/{name}/predicted_time_s"] = s
        todo = {k: float(v) for k, v in values.items() if v is not None and (epoch, k) not in self._logged}
        if not todo:
            return False
        self._at(int(e["window_first"]), epoch)
        for name, v in todo.items():
            self.rec.log(name, self.rr.Scalars([v]))
            self._logged.add((epoch, name))
        return True


def _points(rr: Any, xyz: np.ndarray, rgb: np.ndarray | None, radius: float) -> Any:
    return rr.Points3D.from_fields(clear_unset=True, positions=xyz, colors=rgb, radii=[radius])


def _latency(task: dict[str, Any]) -> float | None:
    """A live task's end-to-end latency (its cloud's publication less its last frame's arrival, seconds;
    `flows.live`), None offline."""
    a, p = task.get("last_arrival_s"), task.get("published_s")
    return None if a is None or p is None else max(0.0, float(p) - float(a))


def layout(camera_ids: list[str]) -> Any:
    """The viewer's opening layout: the 3D scene over the camera frames on the left; on the right the
    quality against A, the controller's decisions and server times (tabs), and the task log."""
    import rerun.blueprint as rrb

    scene: list[Any] = [
        rrb.Tabs(
            rrb.Spatial3DView(origin="world", name="scene"),
            # the background hidden: the people alone (the scene's entity list toggles it per view too)
            rrb.Spatial3DView(
                origin="world", contents=["+ $origin/**", f"- /{BACKGROUND}/**"], name="people"
            ),
        )
    ]
    if camera_ids:
        scene.append(
            rrb.Horizontal(
                *[rrb.Spatial2DView(origin=f"world/cameras/{c}/image", name=c) for c in camera_ids]
            )
        )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*scene, row_shares=[3, 1] if camera_ids else None),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="quality", name="quality vs A"),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="controller/x", name="x per server"),
                    rrb.TimeSeriesView(contents="controller/r", name="r"),
                    rrb.TimeSeriesView(contents="controller/d", name="d"),
                    rrb.TimeSeriesView(contents="controller/Q", name="Q"),
                    rrb.TimeSeriesView(origin="servers", name="server times (s)"),
                    rrb.TimeSeriesView(origin="live", name="model age (s)"),
                ),
                rrb.TextLogView(origin="log", name="tasks"),
            ),
            column_shares=[2, 1],
        ),
        collapse_panels=True,
    )


def _view_coordinates(rr: Any, cameras: list[Any]) -> Any:
    """World axes for the 3D view: the world axis closest to the cameras' mean up direction (-y of an
    OpenCV camera) is up, so that the scene does not open on its side."""
    up = -np.mean([np.asarray(c.R)[1] for c in cameras], axis=0)
    axis = int(np.argmax(np.abs(up)))
    positive = up[axis] > 0
    table = {
        (0, True): "RIGHT_HAND_X_UP",
        (0, False): "RIGHT_HAND_X_DOWN",
        (1, True): "RIGHT_HAND_Y_UP",
        (1, False): "RIGHT_HAND_Y_DOWN",
        (2, True): "RIGHT_HAND_Z_UP",
        (2, False): "RIGHT_HAND_Z_DOWN",
    }
    return getattr(rr.ViewCoordinates, table[(axis, positive)])


def build_recording(
    out_dir: str | Path,
    options: RecordingOptions | None = None,
    *,
    overwrite: bool = False,
    session: str | Path | None = None,
) -> Path:
    """``OUT/viewer/session.rrd`` for OUT as it is now (finished or running). A recording already built
    from the same complete report with the same options is kept unless ``overwrite``. Returns its path."""
    out = Path(out_dir)
    options = options or RecordingOptions()
    target = recording_path(out)
    meta = _read_json(target.with_suffix(".json")) if target.exists() else None
    rep = out / "report.json"
    if (
        not overwrite
        and meta
        and (meta.get("complete") or meta.get("ended"))
        and rep.exists()
        and meta.get("report_mtime_ns") == rep.stat().st_mtime_ns
        and meta.get("options") == asdict(options)
    ):
        return target
    if not out.is_dir():
        raise FileNotFoundError(f"no output folder {out}")
    builder = RecordingBuilder(out, options, session=session)
    try:
        builder.poll()
    finally:
        builder.close()
    return target


def follow(
    out_dir: str | Path,
    options: RecordingOptions | None = None,
    *,
    grpc_url: str | None = None,
    poll_s: float = 2.0,
    stop: threading.Event | None = None,
    session: str | Path | None = None,
    newer_than_ns: int | None = None,
    on_poll: Callable[[RecordingSummary], None] | None = None,
) -> RecordingSummary:
    """Log what is new in OUT each time it changes (``tasks.watch.FolderWatch``: watchfiles, at most
    every MIN_POLL_S; at the latest every ``poll_s`` seconds, the fallback's interval where no file
    events come), until the report says the run is over (complete or cancelled) or ``stop`` is set; after
    ``stop``, one last look, so that what the run wrote at its end is in the recording. ``grpc_url``
    streams to a running viewer too; ``newer_than_ns``: see ``RecordingBuilder``. Writes
    ``session.rrd`` after every poll that logged something and at the end. ``on_poll(summary)`` is
    called after each poll. Returns the summary of what was logged."""
    import time

    from edgerecon.tasks.watch import FolderWatch

    if poll_s <= 0:
        raise ValueError(f"{poll_s=} but expected a positive interval")
    stop = stop or threading.Event()
    builder = RecordingBuilder(
        out_dir, options, grpc_url=grpc_url, session=session, newer_than_ns=newer_than_ns
    )
    own = builder.target.parent.resolve()  # the recording's own writes wake nothing
    watch = FolderWatch(out_dir, stop, ignore=lambda p: Path(p).resolve().is_relative_to(own))

    def look() -> None:
        builder.poll()
        if on_poll is not None:
            on_poll(builder.summary)

    try:
        while True:
            t = time.monotonic()
            look()
            if builder.summary.over:
                break
            stopped = watch.wait(poll_s)
            rest = MIN_POLL_S - (time.monotonic() - t)
            if not stopped and rest > 0:
                stopped = stop.wait(rest)
            if stopped:  # the run's last writes came just before the stop: look once more
                look()
                break
    finally:
        watch.close()
        builder.close()
    logger.info(
        "recording of %s: %d clouds, %d stale, %d cameras, %d epochs%s",
        out_dir,
        len(builder.summary.clouds),
        len(builder.summary.stale),
        len(builder.summary.cameras),
        len(builder.summary.epochs),
        "" if builder.summary.over else " (session not complete)",
    )
    return builder.summary
