"""The session flow's live source (issue 12, `session_flow(follow=True)`): a thread watches the live folder
(`tasks.capture.live.LiveSession`; `tasks.watch.FolderWatch`: watchfiles, polling as its fallback) and
hands the epochs the tasks that became ready, in order; each window
closes when the controller's window size X has arrived (or the session ended), the DD and the reconstructions
of a window run on views of the folder (`tasks.capture.live.view_spec`) with the cameras that delivered.

What a rerun needs to lose nothing is on disk: every task handed out is appended to
``OUT/live-arrivals.jsonl`` (timestamp, arrival times, cameras present and missing, why) as it comes; the
finished reconstructions are found as offline (`tasks.recon.resume.finished_tasks`). A rerun takes the arrival
times from that log, the publication times from the earlier report (else the cloud file's time), and
stamps frames that came while no run watched with their file time (`LiveSession.arrivals_from_mtime`).
No Prefect here: the flow modules call it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from edgerecon.models.latency import end_to_end_latency, model_age
from edgerecon.models.windows import Arrivals, arrival_rate
from edgerecon.tasks.capture.live import LiveSession, ReadyTask, view_spec
from edgerecon.tasks.watch import FolderWatch

logger = logging.getLogger(__name__)

ARRIVALS_LOG = "live-arrivals.jsonl"
# The arrival-time fields a task record gets from its ReadyTask (and a rerun from the log).
ARRIVAL_FIELDS = ("first_arrival_s", "last_arrival_s", "ready_s", "missing", "cameras_present", "why")


class LiveFeed:
    """The ready tasks of one live session, polled by a daemon thread from `start()` to `stop()`."""

    def __init__(self, live: LiveSession, out_dir: Path, *, backlog_limit: int, resumed: bool) -> None:
        self.live = live
        self.out_dir = Path(out_dir)
        self.backlog_limit = int(backlog_limit)
        self.cond = threading.Condition()
        self.tasks: list[ReadyTask] = []
        self.by_ts: dict[int, ReadyTask] = {}
        self.error: BaseException | None = None
        self.max_backlog = 0
        self.backlog_samples: list[tuple[float, int]] = []  # (when, backlog) at each window close
        self.prior = read_prior(self.out_dir) if resumed else {}
        self.published_before = read_published(self.out_dir) if resumed else {}
        self.started_s = time.time()
        live.arrivals_from_mtime = resumed
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, name=f"live-{live.name}", daemon=True)
        self._log = (self.out_dir / ARRIVALS_LOG).open("a")

    # ------------------------------------------------------------ polling
    def start(self) -> LiveFeed:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=10)
        self._log.close()

    def _poll(self) -> None:
        # woken by the live folder's changes (watchfiles; a timed wait where no file events come), and at
        # the latest after poll_interval_s: a task whose camera is late becomes ready on time alone
        watch = FolderWatch(self.live.root, self._stop)
        try:
            while not self._stop.is_set() and not self.live.finished:
                new = self.live.ready()
                with self.cond:
                    for task in new:
                        self.tasks.append(task)
                        self.by_ts[task.timestamp] = task
                        self._log.write(json.dumps(_plain(task)) + "\n")
                    if new:
                        self._log.flush()
                    self.cond.notify_all()
                if not self.live.finished:
                    watch.wait(self.live.config.poll_interval_s)
        except BaseException as exc:  # handed to the flow by `take`
            logger.exception("the live poller of %s failed", self.live.name)
            with self.cond:
                self.error = exc
                self.cond.notify_all()
        finally:
            watch.close()
            with self.cond:
                self.cond.notify_all()

    @property
    def finished(self) -> bool:
        return self.live.finished

    def timestamps(self) -> list[int]:
        with self.cond:
            return [t.timestamp for t in self.tasks]

    def wait_ready(self, n: int, deadline_s: float | None = None) -> list[int]:
        """Block until `n` tasks are out, the session ended or `deadline_s` (`time.monotonic()`) passed;
        returns the timestamps out then."""
        with self.cond:
            while len(self.tasks) < n and not self.live.finished and self.error is None:
                left = None if deadline_s is None else deadline_s - time.monotonic()
                if left is not None and left <= 0:
                    break
                self.cond.wait(timeout=0.5 if left is None else min(0.5, left))
            if self.error is not None:
                raise RuntimeError(
                    f"the live folder {self.live.root} cannot be followed: {self.error}"
                ) from self.error
            return [t.timestamp for t in self.tasks]

    def take(
        self, timestamps: list[int], start: int, size: int, deadline_s: float | None = None
    ) -> list[int]:
        """The next window: `size` tasks from index `start`, waiting for them to arrive (at least one, or
        the session's end, or `deadline_s` once one is there). `timestamps` (the run's list) is extended in
        place with every task out so far."""
        want = start + max(1, size)
        self.wait_ready(start + 1)
        ready = self.wait_ready(want, deadline_s)
        timestamps.extend(ready[len(timestamps) :])
        window = timestamps[start:want]
        self.note_backlog(len(timestamps) - start)
        return window

    def note_backlog(self, backlog: int) -> None:
        self.max_backlog = max(self.max_backlog, int(backlog))
        self.backlog_samples.append((time.time(), int(backlog)))

    def arrivals(self, covered: int) -> Arrivals:
        """The controller's view of the arrivals (`Controller.plan(epoch, arrivals)`): the rate over the
        latest tasks' last frames and the backlog of ready tasks beyond the first `covered`."""
        with self.cond:
            last = [t.last_arrival_s for t in self.tasks]
            backlog = max(0, len(self.tasks) - covered)
        self.max_backlog = max(self.max_backlog, backlog)
        return Arrivals(
            rate=arrival_rate(last) if len(last) >= 2 else None,
            backlog=backlog,
            backlog_limit=self.backlog_limit,
        )

    # ------------------------------------------------------------ views for the workers
    def cameras(self, ts: int) -> list[str]:
        return list(self.by_ts[ts].cameras_present)

    def window_path(self, window: list[int], reference_ts: int | None = None) -> tuple[str, int | None]:
        """The view of a window's DD or scoring: the cameras every task of it delivered (and the reference
        task, when it shares any with them; else no reference), frames up to its last task."""
        cams = set(self.live.camera_ids)
        for ts in window:
            cams &= set(self.cameras(ts))
        if reference_ts is not None and reference_ts in self.by_ts:
            with_ref = cams & set(self.cameras(reference_ts))
            if with_ref:
                cams = with_ref
            else:
                reference_ts = None
        if not cams:  # no camera is common to the whole window: the one with the most frames in it
            counts = {c: sum(c in self.cameras(ts) for ts in window) for c in self.live.camera_ids}
            cams = {max(counts, key=lambda c: counts[c])}
        ids = [c for c in self.live.camera_ids if c in cams]
        return view_spec(self.live.root, ids, max(window)), reference_ts

    def task_path(self, ts: int, upto: int) -> str:
        """The view a task reconstructs from: the cameras it has, frames up to its window's last task."""
        return view_spec(self.live.root, self.cameras(ts), upto)

    # ------------------------------------------------------------ records and the report
    def annotate(self, record: dict[str, Any]) -> None:
        """Add the task's arrival fields; a task an earlier run finished keeps that run's (the cameras it
        was reconstructed from, when its frames came, when its cloud was published)."""
        ts = int(record["timestamp"])
        now = _plain(self.by_ts[ts]) if ts in self.by_ts else {}
        old = self.prior.get(ts) or {}
        for k in ARRIVAL_FIELDS:  # the earlier run saw the frames come: its times are the true ones
            record[k] = old.get(k, now.get(k)) if k.endswith("_s") else now.get(k, old.get(k))
        if record.get("reused") and old:  # reconstructed from the cameras it had then
            for k in ("missing", "cameras_present", "why"):
                record[k] = old.get(k)
        if record.get("reused"):
            record["published_s"] = self.published_before.get(ts, record.get("published_s"))
        if record.get("published_s") is None and record.get("reused") and record.get("cloud"):
            # killed before its epoch's report: the cloud's file time is when it was published
            with contextlib.suppress(OSError):
                record["published_s"] = Path(record["cloud"]).stat().st_mtime

    def summary(
        self, tasks: list[dict[str, Any]], epochs: list[dict[str, Any]], end_s: float
    ) -> dict[str, Any]:
        """The report's `live` block: how the session ended, arrivals, missing cameras, late frames,
        backlog, windows traded for time, end-to-end latency and the age of the latest model."""
        with self.cond:
            out = list(self.tasks)
        pairs = latency_pairs(tasks)
        lat = asdict(end_to_end_latency(pairs)) if pairs else None
        age = None
        if pairs:
            start = min([p[0] for p in pairs] + [t.first_arrival_s for t in out])
            age = asdict(model_age(pairs, start, max(end_s, max(p[1] for p in pairs))))
        # The newest content published, not the last publication: two workers finish out of order, and a
        # task published after a newer one does not make the model shown older (models.latency.model_age).
        newest = max(((p[0], p[1], int(t["timestamp"])) for t, p in _with_pairs(tasks)), default=None)
        return {
            "end_reason": self.live.end_reason,
            "end_marker": self.live.end_marker,
            "tasks_out": len(out),
            "first_arrival_s": min((t.first_arrival_s for t in out), default=None),
            "last_arrival_s": max((t.last_arrival_s for t in out), default=None),
            "arrival_rate_tasks_per_s": arrival_rate([t.last_arrival_s for t in out], last=10**6)
            if len(out) >= 2
            else None,
            "why": {w: sum(1 for t in out if t.why == w) for w in sorted({t.why for t in out})},
            "tasks_missing_cameras": {str(t.timestamp): list(t.missing) for t in out if t.missing},
            "late_frames": [list(x) for x in self.live.late_frames],
            "backlog_limit": self.backlog_limit,
            "max_backlog_tasks": self.max_backlog,
            "epochs_falling_behind": [
                e["epoch"] for e in epochs if (e.get("live") or {}).get("falling_behind")
            ],
            "epochs_traded": [e["epoch"] for e in epochs if (e.get("live") or {}).get("traded")],
            "latency": lat,
            "model_age": age,
            # What a viewer shows as the model's age: now - latest_model.last_arrival_s.
            "latest_model": None
            if newest is None
            else {"timestamp": newest[2], "last_arrival_s": newest[0], "published_s": newest[1]},
            "resumed_arrivals": len(self.prior),
        }


def latency_pairs(tasks: list[dict[str, Any]]) -> list[tuple[float, float]]:
    """(last_arrival_s, published_s) of every task with both (reconstructed or reused, published)."""
    return [p for _, p in _with_pairs(tasks)]


def _with_pairs(tasks: list[dict[str, Any]]) -> list[tuple[dict[str, Any], tuple[float, float]]]:
    out = []
    for t in tasks:
        a, p = t.get("last_arrival_s"), t.get("published_s")
        if t.get("status") == "ok" and a is not None and p is not None:
            out.append((t, (float(a), max(float(p), float(a)))))  # a clock step never makes it negative
    return out


def _plain(task: ReadyTask) -> dict[str, Any]:
    d = asdict(task)
    d["missing"], d["cameras_present"] = list(task.missing), list(task.cameras_present)
    return d


def read_prior(out_dir: Path) -> dict[int, dict[str, Any]]:
    """Timestamp -> the arrival fields an earlier run logged (``live-arrivals.jsonl``; a torn last line
    of a killed run is skipped)."""
    prior: dict[int, dict[str, Any]] = {}
    try:
        lines = (Path(out_dir) / ARRIVALS_LOG).read_text().splitlines()
    except OSError:
        return prior
    for line in lines:
        try:
            d = json.loads(line)
            prior.setdefault(int(d["timestamp"]), d)
        except (ValueError, KeyError, TypeError):
            continue
    return prior


def read_published(out_dir: Path) -> dict[int, float]:
    """Timestamp -> published_s of the ok tasks in the earlier run's (partial) report."""
    try:
        rep = json.loads((Path(out_dir) / "report.json").read_text())
    except (OSError, ValueError):
        return {}
    return {
        int(t["timestamp"]): float(t["published_s"])
        for t in rep.get("tasks") or []
        if t.get("status") == "ok" and t.get("published_s") is not None
    }


# ------------------------------------------------------------------ videos and streams
SPOOL_DIR = "spool"  # under OUT: the image folder that video files and streams are decoded into


def spool_manifest(session: str | Path) -> Path | None:
    """The manifest of ``session`` when a camera's source is a video file or a network stream (a live run
    then follows the image folder they are decoded into: `start_spool`); None for image folders."""
    import tomllib

    from edgerecon.tasks.capture.live_streams import is_stream
    from edgerecon.tasks.capture.session import MANIFEST

    p = Path(session)
    manifest = p / MANIFEST if p.is_dir() else p
    if not manifest.is_file():
        return None  # LiveSession.open says what is missing
    data = tomllib.loads(manifest.read_text())
    for entry in data.get("cameras") or []:
        src = str(entry.get("source", ""))
        if is_stream(src) or (manifest.parent / src).is_file():
            return manifest
    return None


def manifest_name(manifest: Path) -> str:
    """A session's name as its manifest gives it (the folder's name without one)."""
    import tomllib

    return str(tomllib.loads(Path(manifest).read_text()).get("name", Path(manifest).parent.name))


def start_spool(manifest: Path, out_dir: Path) -> tuple[Any, LiveSession]:
    """Decode the session's videos and streams into ``OUT/spool`` (`tasks.capture.live_streams.StreamSpool`: a
    thread per camera, END when every source ended) and open that folder as the live session. A video
    file decodes to the same numbered frames again, so a rerun on the same output resumes; a network
    stream's frames are numbered in arrival order, so a rerun that finds its earlier frames is refused
    (they would be taken for the new stream's)."""
    import tomllib

    from edgerecon.tasks.capture.live import END_MARKER
    from edgerecon.tasks.capture.live_streams import StreamSpool, is_stream
    from edgerecon.tasks.errors import SessionError

    root = Path(out_dir) / SPOOL_DIR
    sources = [str(e.get("source", "")) for e in tomllib.loads(manifest.read_text()).get("cameras") or []]
    if any(is_stream(s) for s in sources) and any((root / "frames").glob("*/*")):
        raise SessionError(
            "this output already holds frames spooled from a network stream, numbered in "
            "arrival order: a new stream cannot resume them; use a new --out",
            file=root,
        )
    (root / END_MARKER).unlink(missing_ok=True)  # the earlier run's marker would end this one at once
    spool = StreamSpool(manifest, root)
    logger.info("spooling %d video/stream sources of %s into %s", len(spool.threads), manifest, root)
    return spool, LiveSession.open(spool.manifest)
