"""Faults during real sessions (issue 10, "Data and faults"; issue 23): this benchmark kills processes,
moves one process's clock and fills a disk.

On one embedded cluster (the default inventory: two reconstruction servers and the DD worker, each a
nanny-supervised process) and rendered `walk` scenes, each session is one `edgerecon` flow process
(``runner.run_direct``, its exit code from ``runner.exit_code``) or one `edgerecon run` command:

- ``kills-<strategy>`` (``arbitrary`` and ``baseline``): ONE long session during which server-1's worker
  process is SIGKILLed ``EDGERECON_RELIABILITY_KILLS`` times (default 10), one kill every 10 s; after each
  kill the benchmark times how long server-1 takes to be offered again (its nanny restarts it), and at
  the end checks that every server is there (issue 23, item 1: the 7th kill had closed the nanny);
- ``N`` sessions with one reconstruction worker SIGKILLed while it runs a reconstruction
  (``EDGERECON_RELIABILITY_N``, default 3);
- one with the DD worker SIGKILLed while it runs a DD window (replaced by its nanny);
- one with the flow process SIGKILLed after its second epoch, then rerun on the same output with another A
  (its controller picks other r): every task the killed run finished must be reused, none recomputed;
- one with its Prefect server SIGKILLed after its first epoch: the session must still end with its report,
  as fast as the other cases and without a traceback. The epochs never wait for Prefect (``flows.engine``);
  once the view finds the API gone, the session's Prefect stops retrying (``PREFECT_CLIENT_MAX_RETRIES``'s
  2^n s backoff took about a minute a call, 644 s for this case before) and stops logging to it
  (``flows.prefect_api.stop_asking_prefect``); 12 s on 2026-12-24;
- ``live-clock+120`` and ``live-clock-120``: a live session (``follow``: the flow follows a folder the
  replayer fills at 1 timestamp a second) whose wall clock steps by +120 s / -120 s 10 s after its first
  task. The step is applied to the flow process only, never to the machine's clock: ``step_clock`` makes
  its ``time.time()`` (and every name bound to it) read an offset from a file that the benchmark rewrites
  from 0 to +120/-120 mid-run, the monotonic clock left alone as a real step (NTP, a clock set by hand)
  leaves it (libfaketime was tried first: see ``step_clock``). The session must end at the END marker
  with every fed timestamp covered;
- ``memory-400MiB``: `edgerecon run` with its own embedded cluster whose server-1 may use 400 MiB (less
  than a task of the scene needs): the tasks that cannot fit are refused before dispatch with the numbers,
  the others run (exit 3, the refusals named in the report); ``memory-300MiB``: an inventory memory no
  worker starts in is one ``error:`` line and exit 2 before anything starts;
- ``full-disk``: `edgerecon run --out` on a 256 KiB tmpfs mounted for the case (needs root; skipped with
  the reason otherwise): one ``error:`` line, exit 2.

Every case's console (the flow process's or command's output, and what the benchmark's own process and
the embedded cluster's workers printed while the case ran) is searched for ``Traceback`` lines: the counts
are in ``console_tracebacks``; the whole benchmark runs in a child process whose output the parent
captures for that. Writes ``benchmarks/results/reliability.json``: ``sessions_completed``, ``tasks_lost``
(selected tasks without an ok cloud), ``finished_tasks_recomputed_on_resume``, ``reports_valid``,
``worker_deaths``, ``kills`` (per kill session: kills, servers back, restart seconds), ``as_expected``
per case, per case details, and when and on what it ran. ``EDGERECON_RELIABILITY_CASES``
(comma-separated: kills, recon, dd, resume, prefect, live, memory, disk) runs only some cases and then
writes ``reliability-partial.json`` instead.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import RESULTS, write_report

N_DEFAULT = 3
KILLS_DEFAULT = 10
KILL_EVERY_S = 10.0
TIMESTAMPS = 16
# A session that outlasts 10 kills 10 s apart: 640 timestamps of this scene took 43 s (arbitrary) and 62 s
# (baseline) once the epochs stopped waiting for Prefect (issue 22), 4 and 6 kills
KILL_TIMESTAMPS = 2000
LIVE_TIMESTAMPS = 45
LIVE_FPS = 1.0
CLOCK_STEP_S = 120
STEP_AFTER_S = 10.0  # after the live session's first task
CHILD = "--child"
HARNESS = "--harness"
MARK = "@@reliability-case"


def _child(params_json: str) -> int:
    """One session in this process (the flow process the benchmark kills); exits with its code. With
    ``EDGERECON_BENCH_CLOCK_FILE`` set, this process's wall clock is stepped from that file (``step_clock``)
    once the flow's modules are loaded."""
    import distributed  # noqa: F401  (loaded before the clock is stepped: step_clock rebinds its names)
    from edgerecon.flows.runner import exit_code, run_direct
    from edgerecon.flows.session_flow import session_flow  # noqa: F401
    from rich.console import Console

    if os.environ.get(CLOCK_FILE_ENV):
        step_clock(os.environ[CLOCK_FILE_ENV])

    outcome = run_direct(json.loads(params_json), Console(file=sys.stderr))
    return exit_code(outcome)


CLOCK_FILE_ENV = "EDGERECON_BENCH_CLOCK_FILE"


def step_clock(path: str) -> None:
    """Step this process's wall clock: ``time.time()`` and ``time.time_ns()`` return the real time plus
    the offset in seconds written in ``path`` (re-read every 50 ms; ``0`` when the file is missing), and
    so does every name already bound to them in a loaded module (``from time import time``, distributed's
    ``metrics.time``), so that no two parts of the process disagree about the wall clock (tornado's
    IOLoop.time() reads ``time.time``, distributed's batched sends ``metrics.time``: stepping only one of
    them stalls every message by the step, which no real step does). ``time.monotonic()`` is left alone,
    as a real step (NTP, a clock set by hand) leaves it; C code (``datetime.now()``) reads the real
    clock. Per process, never the machine's clock. Not libfaketime: its 0.9.10 (Debian 12) with the
    monotonic clock left unfaked (FAKETIME_DONT_FAKE_MONOTONIC=1) fails Python 3.11's ``time.sleep`` (an
    absolute clock_nanosleep on CLOCK_MONOTONIC) with EINVAL, and without that setting it steps the
    monotonic clock too."""
    real, real_ns, mono = time.time, time.time_ns, time.monotonic
    state = {"at": float("-inf"), "offset": 0.0}

    def offset() -> float:
        now = mono()
        if now - state["at"] >= 0.05:
            try:
                state["offset"] = float(Path(path).read_text().strip() or 0)
            except (OSError, ValueError):
                state["offset"] = 0.0
            state["at"] = now
        return state["offset"]

    def stepped() -> float:
        return real() + offset()

    def stepped_ns() -> int:
        return real_ns() + int(offset() * 1e9)

    for mod in list(sys.modules.values()):
        for name, value in list(getattr(mod, "__dict__", {}).items()):
            if value is real or value is real_ns:
                with contextlib.suppress(AttributeError, TypeError):
                    setattr(mod, name, stepped if value is real else stepped_ns)
    time.time = stepped  # type: ignore[assignment]
    time.time_ns = stepped_ns  # type: ignore[assignment]


def _start_session(
    params: dict[str, Any], api_url: str, log: Path, env: dict[str, str] | None = None
) -> subprocess.Popen:
    env = {**os.environ, "PREFECT_API_URL": api_url, **(env or {})}
    fh = log.open("w")
    return subprocess.Popen(
        [sys.executable, "-m", "benchmarks.reliability", CHILD, json.dumps(params)],
        env=env,
        stdout=fh,
        stderr=subprocess.STDOUT,
        cwd=Path(__file__).parents[1],
    )


def _report(out: Path) -> dict[str, Any] | None:
    try:
        return json.loads((out / "report.json").read_text())
    except (OSError, ValueError):
        return None


def _wait(cond: Any, timeout_s: float, what: str, proc: subprocess.Popen | None = None) -> Any:
    """Poll ``cond()`` until it returns something truthy (or the session process ended)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        if proc is not None and proc.poll() is not None:
            return None
        time.sleep(0.1)
    raise TimeoutError(f"{what} not seen within {timeout_s:.0f} s")


def _processing_on(client: Any, name: str, prefix: str) -> str | None:
    """The address of worker ``name`` while it processes a task whose key starts with ``prefix``."""
    from edgerecon.cluster.dispatch import worker_names

    names = worker_names(client)
    for addr, keys in client.processing().items():
        if names.get(addr) == name and any(str(k).startswith(prefix) for k in keys):
            return addr
    return None


def _kill_worker(client: Any, addr: str) -> int:
    pid = int(client.run(os.getpid, workers=[addr])[addr])
    os.kill(pid, signal.SIGKILL)
    return pid


def _kill_tree(pid: int) -> None:
    import psutil

    try:
        proc = psutil.Process(pid)
        for p in [*proc.children(recursive=True), proc]:
            p.kill()
    except psutil.NoSuchProcess:
        pass


def _valid(rep: dict[str, Any] | None, n_tasks: int) -> bool:
    if not rep or not rep.get("complete"):
        return False
    covered = [ts for e in rep["epochs"] for ts in range(e["window_first"], e["window_last"] + 1)]
    return covered == list(range(n_tasks)) and len(rep["tasks"]) == rep["totals"]["selected"]


REFUSED = "refused before dispatch"  # a task the memory check kept off a server: an answer, not a loss


def _lost(rep: dict[str, Any] | None) -> int:
    """Selected tasks without an ok cloud, the ones refused before dispatch (named, by design) aside."""
    if rep is None:
        return 0
    bad = [t for t in rep["tasks"] if t["status"] != "ok"]
    return sum(1 for t in bad if not str(t.get("reason")).startswith(REFUSED))


def _tracebacks(text: str) -> int:
    return sum(1 for ln in text.splitlines() if "Traceback" in ln)


def _mark(name: str, what: str) -> None:
    """A line in this process's console that the parent splits the console at (``_split_console``)."""
    print(f"{MARK} {name} {what}", file=sys.stderr, flush=True)


def _case(
    name: str,
    params: dict[str, Any],
    api_url: str,
    root: Path,
    fault: Any,
    env: dict[str, str] | None = None,
) -> dict[str, Any]:
    out = Path(params["out"])
    log = root / f"{name}.log"
    _mark(name, "begin")
    t0 = time.perf_counter()
    proc = _start_session(params, api_url, log, env)
    try:
        info = fault(proc) or {}
        rc = proc.wait(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
        _mark(name, "end")
    rep = _report(out)
    return {
        "case": name,
        "rc": rc,
        "seconds": round(time.perf_counter() - t0, 1),
        **info,
        "complete": bool(rep and rep.get("complete")),
        "tracebacks_flow_console": _tracebacks(log.read_text(errors="replace")),
        "report": rep,
    }


def _harness() -> None:
    from distributed import Client
    from edgerecon.cluster.dispatch import wait_for_workers
    from edgerecon.cluster.inventory import load_inventory
    from edgerecon.cluster.local import local_cluster
    from edgerecon.cluster.warmup import warm_workers
    from edgerecon.flows.prefect_server import find_or_start
    from edgerecon.tasks.render.session import render_session

    n = int(os.environ.get("EDGERECON_RELIABILITY_N", N_DEFAULT))
    kills = int(os.environ.get("EDGERECON_RELIABILITY_KILLS", KILLS_DEFAULT))
    kill_timestamps = int(os.environ.get("EDGERECON_RELIABILITY_KILL_TIMESTAMPS", KILL_TIMESTAMPS))
    only = {c for c in os.environ.get("EDGERECON_RELIABILITY_CASES", "").split(",") if c}
    want = only or {"kills", "recon", "dd", "resume", "prefect", "live", "memory", "disk"}
    t_start = time.perf_counter()
    root = Path(tempfile.mkdtemp(prefix="edgerecon-bench-reliability-"))
    os.environ.setdefault("EDGERECON_CACHE_DIR", str(root / "cache"))
    manifest = render_session(
        "walk", root / "walk", cameras=3, timestamps=TIMESTAMPS, width=320, height=180, fps=5.0
    )
    server = find_or_start(root / "prefect-home", timeout_s=240)
    inv = load_inventory()
    cases: list[dict[str, Any]] = []
    base = {"session": str(manifest), "window_max": 4, "profile_quality": False, "profile_servers": False}
    try:
        with local_cluster(inv, prefect_api_url=server.api_url) as cluster, Client(cluster) as client:
            wait_for_workers(client, [*inv.server_names, "dd"], timeout_s=180)
            warm_workers(client)
            params = {**base, "scheduler": cluster.scheduler_address}
            victim = inv.server_names[0]

            if "kills" in want:
                long_walk = render_session(
                    "walk",
                    root / "walk-long",
                    cameras=3,
                    timestamps=kill_timestamps,
                    width=320,
                    height=180,
                    fps=5.0,
                )
                cases += _kill_cases(client, inv, params, server.api_url, root, long_walk, kills)
                _write(cases, n, kills, only, time.perf_counter() - t_start, partial=True)

            def kill_recon(proc: subprocess.Popen) -> dict[str, Any]:
                addr = _wait(lambda: _processing_on(client, victim, "recon-"), 600, "a reconstruction", proc)
                if addr is None:
                    return {"killed": None}
                pid = _kill_worker(client, addr)
                wait_for_workers(client, [victim], timeout_s=120)
                return {"killed": f"{victim} pid {pid}"}

            for i in range(n if "recon" in want else 0):
                cases.append(
                    _case(
                        f"recon-worker-{i}",
                        {**params, "out": str(root / f"recon-{i}")},
                        server.api_url,
                        root,
                        kill_recon,
                    )
                )

            def kill_dd(proc: subprocess.Popen) -> dict[str, Any]:
                addr = _wait(
                    lambda: _processing_on(client, inv.dd.name, "timed_call"), 600, "a DD window", proc
                )
                if addr is None:
                    return {"killed": None}
                pid = _kill_worker(client, addr)
                return {"killed": f"{inv.dd.name} pid {pid}"}

            if "dd" in want:
                cases.append(
                    _case("dd-worker", {**params, "out": str(root / "dd")}, server.api_url, root, kill_dd)
                )

            if "resume" in want:
                cases += _resume_cases(params, server.api_url, root)
            if "live" in want:
                live_src = render_session(
                    "walk",
                    root / "walk-live",
                    cameras=3,
                    timestamps=LIVE_TIMESTAMPS,
                    width=320,
                    height=180,
                    fps=5.0,
                )
                cases += _live_cases(params, server.api_url, root, live_src)
            if "disk" in want:
                cases.append(_disk_case(server.api_url, root, manifest, cluster.scheduler_address))
            if "prefect" in want:
                cases.append(_prefect_case(params, root))
        if "memory" in want:  # its own embedded cluster, after this one is closed (2 cores)
            cases += _memory_cases(server.api_url, root, manifest)
    finally:
        server.stop()
    _write(cases, n, kills, only, time.perf_counter() - t_start)


def main() -> None:
    """Run the benchmark (``_harness``) in a child process whose console this one keeps: every case's
    share of it (between the harness's case marks) is searched for tracebacks, added to the report."""
    log = Path(tempfile.mkdtemp(prefix="edgerecon-bench-reliability-console-")) / "console.log"
    with log.open("w") as fh:
        rc = subprocess.call(
            [sys.executable, "-m", "benchmarks.reliability", HARNESS],
            stdout=fh,
            stderr=subprocess.STDOUT,
            cwd=Path(__file__).parents[1],
        )
    text = log.read_text(errors="replace")
    print(text[-3000:])
    only = {c for c in os.environ.get("EDGERECON_RELIABILITY_CASES", "").split(",") if c}
    path = RESULTS / ("reliability-partial.json" if only else "reliability.json")
    if rc != 0 or not path.exists():
        raise SystemExit(f"error: the benchmark's harness ended with exit {rc} (its console: {log})")
    result = json.loads(path.read_text())
    per_case, outside = _split_console(text)
    for c in result["cases"]:
        c["tracebacks_harness_console"] = per_case.get(c["case"], 0)
        c["console_tracebacks"] = c.get("tracebacks_flow_console", 0) + c["tracebacks_harness_console"]
        c["as_expected"] = bool(c.get("as_expected_but_tracebacks")) and c["console_tracebacks"] == 0
    result["as_expected"] = {c["case"]: c["as_expected"] for c in result["cases"] if "skipped" not in c}
    result["console_tracebacks"] = {c["case"]: c["console_tracebacks"] for c in result["cases"]}
    result["console_tracebacks_total"] = sum(result["console_tracebacks"].values())
    result["console_tracebacks_outside_cases"] = outside
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {path} (console: {log})")


def _split_console(text: str) -> tuple[dict[str, int], int]:
    """Traceback lines of the harness's console per case (between its begin and end marks), and outside."""
    per: dict[str, int] = {}
    outside = 0
    case = None
    for ln in text.splitlines():
        if ln.startswith(MARK):
            _, name, what = ln.split()
            case = name if what == "begin" else None
            per.setdefault(name, 0)
        elif "Traceback" in ln:
            if case is None:
                outside += 1
            else:
                per[case] += 1
    return per, outside


def _resume_cases(params: dict[str, Any], api_url: str, root: Path) -> list[dict[str, Any]]:
    """The flow process killed after its second epoch, then rerun on its output with another A."""
    from edgerecon.tasks.recon.reconstruct import preset_config
    from edgerecon.tasks.recon.resume import finished_tasks

    out = root / "resume"

    def kill_flow(proc: subprocess.Popen) -> dict[str, Any]:
        _wait(lambda: (r := _report(out)) and len(r["epochs"]) >= 2, 600, "the second epoch", proc)
        proc.send_signal(signal.SIGKILL)
        return {"killed": f"flow pid {proc.pid}"}

    killed = _case("flow-killed", {**params, "out": str(out)}, api_url, root, kill_flow)
    before = finished_tasks(out, preset_config("fast").key(), "auto")
    rerun = _case("flow-rerun", {**params, "out": str(out), "A": 0.7}, api_url, root, lambda proc: None)
    rep = rerun["report"] or {"tasks": []}
    recomputed = sorted(
        t["timestamp"] for t in rep["tasks"] if t["timestamp"] in before and not t.get("reused")
    )
    planned = {e["epoch"]: e["r"] for e in rep.get("epochs", [])}
    rerun.update(
        finished_before=len(before),
        recomputed=recomputed,
        reused=sum(1 for t in rep["tasks"] if t.get("reused")),
        reused_at_another_r=sorted(
            t["timestamp"] for t in rep["tasks"] if t.get("reused") and t["r"] != planned.get(t["epoch"])
        ),
    )
    return [killed, rerun]


def _prefect_case(params: dict[str, Any], root: Path) -> dict[str, Any]:
    """The session's own Prefect server SIGKILLed after the first epoch."""
    from edgerecon.flows.prefect_server import find_or_start

    own = find_or_start(root / "prefect-home-2", timeout_s=240)
    out = root / "prefect-killed"

    def kill_prefect(proc: subprocess.Popen) -> dict[str, Any]:
        _wait(lambda: (r := _report(out)) and len(r["epochs"]) >= 1, 600, "the first epoch", proc)
        pid = own.process.pid if own.process is not None else None
        if pid:
            _kill_tree(pid)
        return {"killed": f"prefect server pid {pid}"}

    try:
        return _case("prefect-server", {**params, "out": str(out)}, own.api_url, root, kill_prefect)
    finally:
        own.stop()


def _worker_of(client: Any, name: str) -> str | None:
    for addr, w in client.scheduler_info(n_workers=-1)["workers"].items():
        if w.get("name") == name:
            return str(addr)
    return None


def _kill_every(
    client: Any, victim: str, everyone: list[str], kills: int, proc: subprocess.Popen
) -> dict[str, Any]:
    """SIGKILL ``victim``'s worker ``kills`` times, one kill every KILL_EVERY_S from its first
    reconstruction on, while the session ``proc`` runs; time each restart (the worker offered again under
    its name, at a new address); at the end every server of ``everyone`` must be there."""
    from edgerecon.cluster.dispatch import wait_for_workers

    if _wait(lambda: _processing_on(client, victim, "recon-"), 600, "a reconstruction", proc) is None:
        return {"kills": [], "kills_done": 0, "note": "the session ended before its first reconstruction"}
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    for i in range(kills):
        if proc.poll() is not None:
            break
        addr = _worker_of(client, victim)
        row: dict[str, Any] = {"kill": i + 1, "at_s": round(time.monotonic() - t0, 1)}
        rows.append(row)
        if addr is None:
            row.update(back=False, error=f"no {victim} worker to kill")
            break
        try:
            row["pid"] = _kill_worker(client, addr)
        except Exception as exc:  # the worker went between the lookup and the kill: reported
            row.update(back=False, error=f"{type(exc).__name__}: {exc}")
            continue
        t_kill = time.monotonic()
        try:
            _wait(lambda a=addr: (w := _worker_of(client, victim)) is not None and w != a, 90, "restart")
            row.update(back=True, restart_s=round(time.monotonic() - t_kill, 2))
        except TimeoutError:
            row.update(back=False, restart_s=None)
        time.sleep(max(0.0, t0 + (i + 1) * KILL_EVERY_S - time.monotonic()))
    try:
        wait_for_workers(client, everyone, timeout_s=90)
        all_back = True
    except TimeoutError:
        all_back = False
    back = [r["restart_s"] for r in rows if r.get("back")]
    return {
        "victim": victim,
        "kills_done": sum(1 for r in rows if "pid" in r),
        "servers_back_after_every_kill": all(r.get("back") for r in rows) and all_back,
        "every_server_there_at_the_end": all_back,
        "restart_s_min": min(back, default=None),
        "restart_s_max": max(back, default=None),
        "session_still_running_after_last_kill": proc.poll() is None,
        "kills": rows,
    }


def _kill_cases(
    client: Any, inv: Any, params: dict[str, Any], api_url: str, root: Path, manifest: Path, kills: int
) -> list[dict[str, Any]]:
    victim = inv.server_names[0]
    everyone = [*inv.server_names, "dd"]
    rows = []
    for strategy in ("arbitrary", "baseline"):
        row = _case(
            f"kills-{strategy}",
            {
                **params,
                "session": str(manifest),
                "strategy": strategy,
                "out": str(root / f"kills-{strategy}"),
            },
            api_url,
            root,
            lambda proc: _kill_every(client, victim, everyone, kills, proc),
        )
        rows.append(row)
    return rows


REPLAY = """
import sys
from edgerecon.tasks.capture.replay_capture import replay_capture
res = replay_capture(sys.argv[1], sys.argv[2], fps=float(sys.argv[3]), timestamps=int(sys.argv[4]))
print(len(res.timestamps), "timestamps written")
"""


def _live_cases(params: dict[str, Any], api_url: str, root: Path, src: Path) -> list[dict[str, Any]]:
    """A live session (the flow following a folder the replayer fills at LIVE_FPS) whose wall clock
    steps by +CLOCK_STEP_S or -CLOCK_STEP_S a third of the way in: in the flow process (``step_clock``),
    never the machine's."""
    rows = []
    for step in (CLOCK_STEP_S, -CLOCK_STEP_S):
        name = f"live-clock{step:+d}"
        clock = root / f"{name}.offset"
        clock.write_text("0\n")
        live_dir = root / f"{name}-capture"
        feed_log = (root / f"{name}-replay.log").open("w")
        feeder = subprocess.Popen(
            [sys.executable, "-c", REPLAY, str(src), str(live_dir), str(LIVE_FPS), str(LIVE_TIMESTAMPS)],
            stdout=feed_log,
            stderr=subprocess.STDOUT,
        )
        _wait(lambda d=live_dir: (d / "session.toml").exists(), 120, "the live folder", feeder)

        out = root / f"{name}-out"

        def fault(proc: subprocess.Popen, clock: Path = clock, step: int = step, out: Path = out) -> dict:
            # the step once the session follows the folder (its first task handed out), then 10 s on
            arrivals = out / "live-arrivals.jsonl"
            _wait(lambda: arrivals.exists() and arrivals.stat().st_size > 0, 300, "the first live task", proc)
            t0 = time.monotonic()
            while time.monotonic() - t0 < STEP_AFTER_S and proc.poll() is None:
                time.sleep(0.2)
            clock.write_text(f"{step}\n")
            lines = arrivals.read_text().splitlines() if arrivals.exists() else []
            return {"clock_step_s": step, "tasks_handed_out_before_the_step": len(lines)}

        try:
            row = _case(
                name,
                {**params, "session": str(live_dir), "out": str(out), "follow": True},
                api_url,
                root,
                fault,
                env={CLOCK_FILE_ENV: str(clock)},
            )
        finally:
            if feeder.poll() is None:
                feeder.wait(timeout=300)
            feed_log.close()
        rep = row["report"] or {}
        covered = {ts for e in rep.get("epochs", []) for ts in range(e["window_first"], e["window_last"] + 1)}
        row.update(
            how="step_clock: time.time()/time.time_ns() of the flow process stepped (the workers' not)",
            timestamps_fed=LIVE_TIMESTAMPS,
            timestamps_covered=len(covered & set(range(LIVE_TIMESTAMPS))),
            end_reason=(rep.get("live") or {}).get("end_reason"),
            ended=rep.get("ended"),
            latency_max_s=(rep.get("totals") or {}).get("latency_max_s"),
            latency_p50_s=(rep.get("totals") or {}).get("latency_p50_s"),
            replay_rc=feeder.returncode,
        )
        rows.append(row)
    return rows


def _cli_case(name: str, args: list[str], api_url: str, root: Path, out: Path) -> dict[str, Any]:
    """One `edgerecon` command (its console captured, searched for tracebacks and error lines)."""
    exe = Path(sys.executable).with_name("edgerecon")
    _mark(name, "begin")
    t0 = time.perf_counter()
    try:
        res = subprocess.run(
            [str(exe), *args],
            capture_output=True,
            text=True,
            timeout=900,
            env={**os.environ, "PREFECT_API_URL": api_url, "COLUMNS": "200"},
        )
    finally:
        _mark(name, "end")
    text = res.stdout + res.stderr
    (root / f"{name}.log").write_text(text)
    rep = _report(out)
    return {
        "case": name,
        "rc": res.returncode,
        "seconds": round(time.perf_counter() - t0, 1),
        "complete": bool(rep and rep.get("complete")),
        "error_lines": [ln for ln in text.splitlines() if ln.startswith("error: ")],
        "tracebacks_flow_console": _tracebacks(text),
        "report": rep,
    }


def _inventory(root: Path, memory: str) -> Path:
    from edgerecon.cluster import inventory as inventory_module

    default = Path(inventory_module.__file__).with_name("default_inventory.toml")
    text = default.read_text().replace(
        '"default_profiles.toml"', f'"{default.with_name("default_profiles.toml")}"'
    )
    old = 'name = "server-1"\naddress = "local"\nthreads = 2\nmemory = "2GiB"'
    if old not in text:
        raise RuntimeError("the default inventory's server-1 entry changed: update the benchmark")
    path = root / f"inventory-{memory}.toml"
    path.write_text(text.replace(old, old.replace('"2GiB"', f'"{memory}"')))
    return path


RUN_ARGS = ["--no-profile", "--no-viewer", "--direct", "--strategy", "traditional", "--window-max", "4"]


def _memory_cases(api_url: str, root: Path, manifest: Path) -> list[dict[str, Any]]:
    """`edgerecon run` on its own embedded cluster whose server-1 may use 400 MiB (below a task's
    estimate), and 300 MiB (no worker starts in it)."""
    rows = []
    for memory in ("400MiB", "300MiB"):
        out = root / f"memory-{memory}"
        inv = _inventory(root, memory)
        row = _cli_case(
            f"memory-{memory}",
            ["run", str(manifest), "--out", str(out), "-i", str(inv), *RUN_ARGS],
            api_url,
            root,
            out,
        )
        rep = row["report"] or {"tasks": []}
        refused = [t for t in rep["tasks"] if str(t.get("reason", "")).startswith(REFUSED)]
        row.update(
            inventory_memory_server_1=memory,
            refused_before_dispatch=len(refused),
            refused_servers=sorted({t["server"] for t in refused}),
            refusal_example=refused[0]["reason"] if refused else None,
            ran_ok=sum(1 for t in rep["tasks"] if t["status"] == "ok"),
            paused_for_memory=[
                e.get("paused_for_memory") for e in rep.get("epochs", []) if e.get("paused_for_memory")
            ],
        )
        rows.append(row)
    return rows


def _disk_case(api_url: str, root: Path, manifest: Path, scheduler: str) -> dict[str, Any]:
    """`edgerecon run --out` on a 256 KiB tmpfs (it fills during the run)."""
    mnt = root / "full-disk"
    mnt.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)], capture_output=True, text=True
    )
    if mounted.returncode != 0:
        return {"case": "full-disk", "skipped": f"no tmpfs could be mounted: {mounted.stderr.strip()}"}
    try:
        out = mnt / "run"
        row = _cli_case(
            "full-disk",
            ["run", str(manifest), "--out", str(out), "--scheduler", scheduler, *RUN_ARGS],
            api_url,
            root,
            out,
        )
        row["how"] = "a 256 KiB tmpfs mounted for the case as --out's filesystem"
        return row
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


# What each case must end with besides its console's 0 tracebacks: a session that completes, or one clean
# error line (exit 2); the killed flow's own run ends killed (its rerun is the scored session).
CLEAN_ERROR_CASES = ("memory-300MiB", "full-disk")


def _n_tasks(case: str) -> int:
    if case.startswith("kills-"):
        return int(os.environ.get("EDGERECON_RELIABILITY_KILL_TIMESTAMPS", KILL_TIMESTAMPS))
    if case.startswith("live-"):
        return LIVE_TIMESTAMPS
    return TIMESTAMPS


def _expected(c: dict[str, Any]) -> bool:
    """The case ended as it should (tracebacks aside: the parent adds them)."""
    name = c["case"]
    if name == "flow-killed":
        return c["rc"] == -9
    if name in CLEAN_ERROR_CASES:
        return c["rc"] == 2 and len(c.get("error_lines", [])) == 1
    if name == "memory-400MiB":  # the refused tasks fail by design: exit 3 naming them
        return c["complete"] and c["rc"] == 3 and c["refused_before_dispatch"] > 0 and c["ran_ok"] > 0
    ok = c["complete"] and c["rc"] == 0 and c["tasks_lost"] == 0 and c["valid"]
    if name.startswith("kills-"):
        ok = ok and c["kills_done"] >= 1 and c["servers_back_after_every_kill"]
    if name.startswith("live-"):
        ok = ok and c["timestamps_covered"] == LIVE_TIMESTAMPS and c["end_reason"] != "idle-timeout"
    return ok


def _write(
    cases: list[dict[str, Any]], n: int, kills: int, only: set[str], seconds: float, partial: bool = False
) -> None:
    cases = [dict(c) for c in cases]
    ran = [c for c in cases if "skipped" not in c]
    scored = [c for c in ran if c["case"] not in ("flow-killed", *CLEAN_ERROR_CASES)]
    reports = {c["case"]: c.pop("report", None) for c in cases}
    for c in ran:
        rep = reports[c["case"]]
        c["tasks_lost"] = _lost(rep) if c["case"] != "flow-killed" else None
        c["worker_deaths"] = len((rep or {}).get("worker_deaths", []))
        c["death_causes"] = [d.get("cause") for d in (rep or {}).get("worker_deaths", [])]
        c["valid"] = _valid(rep, _n_tasks(c["case"])) if c["case"] != "flow-killed" else bool(rep)
        c["as_expected_but_tracebacks"] = _expected(c)
    rerun = next((c for c in cases if c["case"] == "flow-rerun"), None)
    kill_rows = [c for c in ran if c["case"].startswith("kills-")]
    result = {
        "complete": not partial,
        "scene": {"scenario": "walk", "cameras": 3, "timestamps": TIMESTAMPS, "size": [320, 180], "fps": 5.0},
        "kill_scene_timestamps": _n_tasks("kills-"),
        "live_scene": {"timestamps": LIVE_TIMESTAMPS, "fed_per_s": LIVE_FPS, "clock_step_s": CLOCK_STEP_S},
        "cluster": "embedded default inventory (server-1, server-2, dd; nanny-supervised processes)",
        "kills_per_session": kills,
        "kill_every_s": KILL_EVERY_S,
        "kills": {
            c["case"]: {
                k: c.get(k)
                for k in (
                    "kills_done",
                    "servers_back_after_every_kill",
                    "restart_s_min",
                    "restart_s_max",
                    "complete",
                    "tasks_lost",
                )
            }
            for c in kill_rows
        },
        "n_recon_kill_sessions": n if not only or "recon" in only else 0,
        "sessions_completed": sum(1 for c in scored if c["complete"]),
        "sessions": len(scored),
        "tasks_lost": sum(c["tasks_lost"] or 0 for c in scored),
        "finished_tasks_recomputed_on_resume": None if rerun is None else len(rerun["recomputed"]),
        "reports_valid": sum(1 for c in scored if c["valid"]),
        "worker_deaths": sum(c["worker_deaths"] for c in scored),
        "exit_codes": {c["case"]: c.get("rc") for c in cases},
        "skipped": {c["case"]: c["skipped"] for c in cases if "skipped" in c},
        "cases": cases,
        "seconds": round(seconds, 1),
        "notes": "flow-killed is the interrupted run (SIGKILL, rc -9, partial report); flow-rerun resumes it "
        "with A = 0.7. memory-300MiB and full-disk must end with one error: line and exit 2 (not scored as "
        "sessions); memory-400MiB completes with exit 3, its refused tasks named. as_expected adds 0 console "
        "tracebacks to as_expected_but_tracebacks. The pose2sim_single worker-death figure of the issue "
        "is not measured here.",
    }
    write_report("reliability" if not only else "reliability-partial", result)
    if not partial:
        print(json.dumps({k: v for k, v in result.items() if k != "cases"}, indent=1))


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == CHILD:
        raise SystemExit(_child(sys.argv[2]))
    if len(sys.argv) > 1 and sys.argv[1] == HARNESS:
        _harness()
    else:
        main()
