"""Which quality the controller observes: F-scores against references, audits, or the held-out-view proxy.

The paper's controller (Sec. 4.2, 5.4) observes the F-score of every task against a reference cloud. In the
field there is none: with ``quality_signal="audit"`` (the default, ``"auto"``, when a session has no
references; issue 21, docs/audit.md) the session reconstructs a random sample of its tasks at r = 1 and
scores against each what it delivered for that timestamp, so A keeps its meaning (an F-score against the
same pipeline at r = 1); its F(r) profile is scored against the profile task's own r = 1 cloud.
``"proxy"`` observes the leave-one-camera-out score of ``tasks.recon.holdout`` instead (a diagnostic: it
has no absolute scale, A is read relative to the session's own best, ``observed_target``). ``"none"``
runs blind (the controller plans on its expected quality).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

QualitySignal = Literal["auto", "reference", "audit", "proxy", "none"]
QUALITY_SIGNALS: tuple[str, ...] = ("auto", "reference", "audit", "proxy", "none")
AUDIT_SHARE = 0.10  # the user's default budget for audits: a share of the session's time (issue 21)
AUDIT_PRIORITY = -1  # an audit's Dask priority: below the reconstructions' 0 (a full server runs them first)


def resolve_signal(requested: str, has_reference: bool) -> str:
    """The signal a run observes: ``requested``, with "auto" -> "reference" when the session has
    references, else "audit". Asking for references that do not exist is an error."""
    if requested not in QUALITY_SIGNALS:
        raise ValueError(f"quality_signal={requested!r} but expected one of {QUALITY_SIGNALS}")
    if requested == "auto":
        return "reference" if has_reference else "audit"
    if requested == "reference" and not has_reference:
        raise ValueError(
            "quality_signal='reference' but the session has no reference clouds: run "
            "`edgerecon gold` first, or use quality_signal='audit' (r = 1 audits of sampled tasks)"
        )
    return requested


def holdout_wanted(asked: bool, signal: str, has_reference: bool) -> bool:
    """Whether the tasks compute the held-out-view score (a diagnostic, median 52 % of a full-resolution
    task's time on pose2sim): when asked (``--holdout``), when the run observes it (``proxy``), or on a
    session without references; never otherwise."""
    return bool(asked) or signal == "proxy" or not has_reference


def record_proxy(record: dict[str, Any]) -> float | None:
    """A task record's held-out-view score (``details["holdout"]["proxy"]``), None when it has none."""
    hold = (record.get("details") or {}).get("holdout")
    if isinstance(hold, dict) and isinstance(hold.get("proxy"), int | float):
        return float(hold["proxy"])
    return None


def proxy_scale(quality_profile: dict[str, Any] | None) -> float | None:
    """The held-out-view score of the session's first task at the largest profiled ratio (r = 1): the
    quality profile's own measurement (None without one, or when it scored 0)."""
    if not quality_profile or not quality_profile.get("ratios"):
        return None
    ratios, scores = quality_profile["ratios"], quality_profile.get("fscores") or []
    best = max(range(len(ratios)), key=lambda i: ratios[i])
    if best >= len(scores) or not isinstance(scores[best], int | float) or not scores[best] > 0:
        return None
    return float(scores[best])


def observed_target(
    A: float, signal: str, quality_profile: dict[str, Any] | None
) -> tuple[float, float | None]:
    """(A on the scale of the quality the run observes, the scale or None). An F-score against references
    is read as it is. The held-out-view proxy is not: the same F-score gives ~0.2-0.35 on a hull from a
    4-camera surround rig and ~0.55-0.85 on stereo from an arc (``benchmarks/results/reconstruction.json``,
    ``proxy``), so an A chosen for F-scores may lie out of any run's reach. On the proxy A is therefore a
    share of the session's own best, the first task's score at r = 1 (``proxy_scale``): A = 0.9 asks for 90 %
    of it. Without a quality profile A stays as given (absolute)."""
    if signal != "proxy":
        return A, None
    scale = proxy_scale(quality_profile)
    return (A, None) if scale is None else (A * scale, scale)


def task_scorer(
    signal: str, sess: Any, tau: float | None, ref_dir: Path | None, audit_cloud: str | None = None
) -> Callable[[int, dict[str, Any]], float | None]:
    """score(timestamp, record) of one reconstructed task under ``signal``: its F-score against its
    reference, against ``audit_cloud`` (``audit``: the same task at r = 1; None without one), or its
    recorded held-out-view score (None when the record has none)."""
    if signal == "proxy":
        return lambda _ts, rec: record_proxy(rec)
    from edgerecon.tasks.quality import fscore, reference_cloud

    distance = _fscore_tau(tau)
    if signal == "audit":
        if audit_cloud is None:
            return lambda _ts, _rec: None
        return lambda _ts, rec: float(fscore(rec["cloud"], audit_cloud, distance).fscore)
    return lambda ts, rec: float(fscore(rec["cloud"], reference_cloud(sess, ts, ref_dir), distance).fscore)


def _fscore_tau(tau: float | None) -> float:
    """``tau``, which an F-score against references needs (None: the session has none)."""
    if tau is None:
        raise ValueError("an F-score needs tau; the session has no references")
    return tau


def staleness(
    signal: str,
    sess: Any,
    cloud: str,
    window: Sequence[int],
    *,
    tau: float | None,
    ref_dir: Path | None,
    preset: str | None,
    out_dir: Path,
) -> list[float]:
    """The first task's cloud scored against every task of ``window`` (how quality decays with the age of
    the cloud that stands for skipped tasks, Sec. 5.2's A(d) profile): F-scores against each task's
    reference, or the first task's held-out cloud against each task's held-out view."""
    if signal == "proxy":
        from edgerecon.tasks.recon.holdout import read_holdout, score_holdout
        from edgerecon.tasks.recon.reconstruct import preset_config

        held = read_holdout(Path(cloud).parent)
        config = preset_config(preset)
        return [float(score_holdout(sess, int(t), held, config, out_dir).proxy) for t in window]
    from edgerecon.tasks.quality import fscore_prepared, prepare, prepare_reference, reference_cloud

    distance = _fscore_tau(tau)
    src = prepare(cloud, distance)
    return [
        fscore_prepared(src, prepare_reference(reference_cloud(sess, t, ref_dir), distance), distance).fscore
        for t in window
    ]


# ------------------------------------------------------------------------------------------------ audits
def audit_task(
    session_path: str,
    timestamp: int,
    delivered: str | None,
    out_dir: str,
    backend: str,
    preset: str | None,
    tau: float,
) -> dict[str, Any]:
    """One audit, on a server: task ``timestamp`` at r = 1 (the audit reference, kept in ``out_dir`` as
    the better output for that timestamp) and the F-score of the ``delivered`` cloud against it (its cloud
    at the epoch's r, or the stale stand-in; None, nothing delivered, scores 0). Runs as a worker task, so
    no Prefect here."""
    from edgerecon.cluster.work import open_session
    from edgerecon.tasks.quality import fscore
    from edgerecon.tasks.recon.reconstruct import RECON_PRESETS, reconstruct_task_safe

    config = RECON_PRESETS[preset] if preset else None
    rec = reconstruct_task_safe(
        open_session(session_path),
        int(timestamp),
        1.0,
        Path(out_dir),
        backend=backend,
        config=config,
        holdout=False,
    ).to_dict()
    if rec["status"] != "ok":
        return {"timestamp": int(timestamp), "fscore": None, "cloud": None, "reason": rec.get("reason")}
    f = 0.0 if delivered is None else float(fscore(delivered, rec["cloud"], tau).fscore)
    return {"timestamp": int(timestamp), "fscore": f, "cloud": str(rec["cloud"]), "reused": rec["reused"]}


@dataclass(frozen=True)
class AuditSlot:
    """Where one audit goes in an epoch (``place_audits``): its server, whether it fits the server's idle
    time (``idle``: predicted to end within the epoch's Z, or on a server the plan leaves empty,
    ``spare``, so it adds no wall time), and the seconds it is predicted to add to the epoch otherwise
    (``extra_s``: what the share budget is charged)."""

    server: str
    idle: bool
    extra_s: float
    finish_s: float
    spare: bool = False


def place_audits(
    n: int,
    models: Sequence[Any],
    x: Mapping[str, int],
    r: float,
    Z: float,
    scale: float = 1.0,
    running: Mapping[str, int] | None = None,
    *,
    spare: bool = True,
) -> list[AuditSlot]:
    """Where ``n`` audits (one task at r = 1 each) go while an epoch reconstructs x_k tasks at ratio r on
    server k, the epoch lasting Z = max_k C_k(x_k, r) (Eq. 2-3): server k is busy C_k(x_k, r) and idles
    Z - C_k. A server the plan leaves empty (x_k = 0, x_max >= 2, no audit ``running`` there) is spare:
    it takes one audit whatever its length (``spare``: it may run on past the epoch, holding one of the
    server's x_max slots; a later window that needs them all waits, which ``added_seconds`` measures).
    Otherwise an audit on a server with a free slot (x_k below x_max) runs beside the batch and adds its
    marginal time O_k(1) / norm (P_k(x + 1) - P_k(x)); on a full one it waits for a slot (its Dask
    priority is below the reconstructions') and takes C_k(1, 1) after the batch; an audit still
    ``running`` there counts as one more task at r = 1 first. Each audit takes the server where it ends
    first: ``idle`` when that is within the epoch, else it is charged the seconds it lengthens the epoch
    by (which later audits may then use). ``scale`` multiplies the audits' model time (the box's measured
    r = 1 task over the model's). Returns the slots in order of placement; a caller that refuses a
    charged slot must refuse every later one (they assume it was placed). ``spare=False``: no server is
    spare (after the session's last window every audit lengthens it)."""
    if n < 0 or not math.isfinite(Z) or Z < 0 or scale <= 0:
        raise ValueError(f"{n=}, {Z=}, {scale=} but expected n >= 0, a finite Z >= 0 and scale > 0")
    run = dict(running or {})
    by = {m.name: m for m in models}
    busy = {
        k: float(m.batch_time(int(x.get(k, 0)), r)) + scale * run.get(k, 0) * float(m.batch_time(1, 1.0))
        for k, m in by.items()
    }
    used = {k: int(x.get(k, 0)) + run.get(k, 0) for k in by}
    empty = [k for k, m in by.items() if spare and not x.get(k) and not run.get(k) and m.x_max >= 2]
    out: list[AuditSlot] = []
    z = float(Z)

    def finish(name: str) -> float:
        m, k = by[name], used[name]
        if k < m.x_max:  # a free slot: the batch grows by one task at r = 1
            prev = float(m.batch_time_full(k)) if k > 0 else 0.0
            cost = max(0.0, float(m.single_time(1.0)) / m.norm * (float(m.batch_time_full(k + 1)) - prev))
        else:  # full: after the batch's first slot frees, alone
            cost = float(m.batch_time(1, 1.0))
        return busy[name] + scale * cost

    for _ in range(n if by else 0):
        if empty:
            name = empty.pop(0)
            end_s = finish(name)
            busy[name], used[name] = end_s, used[name] + 1
            out.append(AuditSlot(name, True, 0.0, end_s, spare=True))
            continue
        end_s, name = min((finish(k), k) for k in by)
        busy[name], used[name] = end_s, used[name] + 1
        extra = max(0.0, end_s - z)
        out.append(AuditSlot(name, extra <= 1e-9, extra, end_s))
        z = max(z, end_s)
    return out


def added_seconds(recon: Sequence[Mapping[str, Any]], audits: Sequence[Mapping[str, Any]]) -> float:
    """The wall time audits added to one epoch's reconstructions (measured, docs/audit.md): a task that
    started while an audit held a slot of its server waited for it (the overlap of [the epoch's first
    start, its start] with the audits there); each server's batch is shifted by its longest wait, and the
    epoch is lengthened by max_k end_k - max_k (end_k - wait_k). ``recon``/``audits``: dicts with
    ``server``, ``start`` and ``end`` (wall seconds, as ``dispatch.timed_call`` gives them)."""
    runs = [q for q in recon if q.get("start") is not None and q.get("end") is not None]
    if not runs:
        return 0.0
    first = min(float(q["start"]) for q in runs)
    end: dict[str, float] = {}
    wait: dict[str, float] = {}
    for q in runs:
        k, s = str(q["server"]), float(q["start"])
        w = 0.0
        for a in audits:
            if str(a.get("server")) == k and a.get("start") is not None and a.get("end") is not None:
                w = max(w, min(s, float(a["end"])) - max(first, float(a["start"])))
        end[k] = max(end.get(k, -math.inf), float(q["end"]))
        wait[k] = max(wait.get(k, 0.0), w)
    return max(0.0, max(end.values()) - max(end[k] - wait[k] for k in end))


class SessionAudits:
    """The audits of one session without references (issue 21, docs/audit.md): which tasks to audit
    (``models.audit.SystematicSampler``, one stream per stratum at inclusion probability ``pi``), every
    task's predicted quality (F(r) of Eq. 1 for a selected task, what A(d) F(r) leaves for a skipped one,
    Sec. 5.2 / 5.4) and the audited F-scores; ``estimate`` is the difference estimate of
    ``models.audit.difference_estimate``.

    The design is fixed once, at the end of the first epoch (``start``): pi = (the audits the servers'
    idle time is predicted to hold over the session + the budget's) / N. The budget is ``share`` of the
    session's time T (estimated as the larger of the first plan's Z N / X and the first window's pace),
    in seconds of wall time the audits may add (``budget_s``); an audit costs it nothing when it fits a
    server's idle time (``place_audits``). The audits wait in ``pending`` until a window's
    reconstructions are running, go to the idle slots of that window first, then to the budget; what
    neither takes waits for the next window's idle time. ``added_s`` is the wall time they added,
    measured from the reconstructions that waited for them (``added_seconds``) plus the session's tail."""

    def __init__(self, share: float, seed: int, n_tasks: int, budget: int | None = None) -> None:
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"audit share {share} but expected a share in [0, 1]")
        self.share, self.seed, self.n_tasks = float(share), int(seed), int(n_tasks)
        self.sampler: Any = None
        self.pi: float | None = None
        self.budget: int | None = None
        self.fixed_budget = budget  # audits a session, set by the caller instead of share x T
        self.audit_task_s: float | None = None
        self.session_estimate_s: float | None = None
        self.idle_expected = 0  # audits the idle time of the session's epochs is predicted to hold
        self.predicted: dict[int, float] = {}
        self.strata: dict[int, str] = {}
        self.audited: dict[int, float] = {}
        self.entries: list[dict[str, Any]] = []
        self.seconds = 0.0
        self.failed: list[dict[str, Any]] = []
        self.created = time.perf_counter()  # the epochs start: the first window's pace estimates T
        self.measured_task_s: float | None = None  # the F(r) profile's r = 1 task on this box, if measured
        self.cost_scale = 1.0  # an audit's time on this box over the servers' model
        self.cost_seen: list[float] = []  # the audits' measured time over the model, as they come in
        self.pending: list[dict[str, Any]] = []  # sampled, not yet submitted (waiting for idle time)
        self.inflight: list[dict[str, Any]] = []  # submitted: their Dask futures under "future"
        self.placed: dict[int, dict[str, int]] = {}  # epoch -> audits placed beside its reconstructions
        self.dropped: list[dict[str, Any]] = []  # sampled, never run: the budget was spent at the end
        self.charged_s = 0.0  # the predicted seconds of the audits charged to the budget
        self.tail_s = 0.0  # the session's end waiting for its last audits (measured)
        self.recon: dict[int, list[dict[str, Any]]] = {}  # epoch -> its reconstructions' server/start/end

    def start(
        self, session_time_s: float, audit_task_s: float, idle_per_epoch: float = 0.0, epochs: int = 1
    ) -> None:
        """The design, fixed before the first audit: budget = floor(share T / t_audit) audits charged to the
        share, ``idle_per_epoch`` x (``epochs`` - 1) more in the servers' idle time (an epoch's audits run
        beside the next window's reconstructions: the last window has none after it), pi = their sum / N.
        A share of 0 turns audits off, idle time included."""
        import numpy as np
        from edgerecon.models.audit import SystematicSampler, audit_budget, session_pi

        self.session_estimate_s, self.audit_task_s = float(session_time_s), float(audit_task_s)
        # no server model to cost an audit with (a FixedSchedule): no audit rather than a guess
        ok = audit_task_s > 0 and session_time_s >= 0
        self.budget = audit_budget(session_time_s, self.share, audit_task_s) if ok else 0
        on = ok and self.share > 0
        idle = max(0.0, float(idle_per_epoch)) * max(0, int(epochs) - 1)
        self.idle_expected = math.floor(idle + 1e-9) if on else 0
        if self.fixed_budget is not None:
            self.budget, self.idle_expected = int(self.fixed_budget), 0
        self.pi = session_pi(self.budget + self.idle_expected, self.n_tasks)
        self.sampler = SystematicSampler.create(self.pi, np.random.default_rng(self.seed))

    def budget_s(self, elapsed_s: float) -> float:
        """The wall time the audits may add: ``share`` of the session's time, projected from its pace so
        far (``elapsed_s`` over the tasks covered, times N; the first estimate before any is covered),
        never less than what has passed; unbounded when the caller fixed the number of audits."""
        if self.fixed_budget is not None:
            return math.inf
        covered = len(self.predicted)
        T = float(self.session_estimate_s or 0.0) if not covered else elapsed_s * self.n_tasks / covered
        return self.share * max(T, float(elapsed_s))

    def spent_s(self) -> float:
        """The budget spent: the larger of the charged audits' predicted seconds and the measured ones."""
        return max(self.charged_s, self.added_s())

    def window(
        self, selected: list[int], skipped: list[int], failed: list[int], r: float, plan: dict, f: Any
    ) -> list[int]:
        """Predict the window's tasks and return those to audit (failed ones are known: 0, no audit)."""
        from edgerecon.models.audit import split_prediction
        from edgerecon.models.curves import quality_vs_ratio

        pred = plan.get("expected_quality")
        fr = min(1.0, max(0.0, float(quality_vs_ratio(r, f) if f is not None else (pred or 0.0))))
        n = len(selected) + len(skipped) + len(failed)
        skip = split_prediction(float(pred if pred is not None else fr), fr, len(selected), n)
        self.predicted.update(dict.fromkeys(selected, fr))
        self.predicted.update(dict.fromkeys(skipped, skip))
        self.strata.update(dict.fromkeys(selected, "selected"))
        self.strata.update(dict.fromkeys(skipped, "skipped"))
        for ts in failed:  # nothing delivered, nothing to audit: quality 0, predicted 0
            self.predicted[ts], self.strata[ts], self.audited[ts] = 0.0, "selected", 0.0
        return self.sampler.window(selected, skipped) if self.sampler is not None else []

    def note_recon(self, epoch: int, records: Sequence[Mapping[str, Any]]) -> None:
        """The server, start and end of epoch ``epoch``'s reconstructions (what ``added_seconds`` reads)."""
        self.recon[epoch] = [
            {"server": q.get("server"), "start": q.get("start"), "end": q.get("end")}
            for q in records
            if q.get("start") is not None and not q.get("reused")
        ]

    def added_by_epoch(self) -> dict[int, float]:
        """Measured seconds the audits added to each epoch's reconstructions (``added_seconds``)."""
        runs = [e for e in self.entries if e.get("start") is not None] + [
            f for f in self.failed if f.get("start") is not None
        ]
        return {e: added_seconds(recs, runs) for e, recs in sorted(self.recon.items())}

    def added_s(self) -> float:
        """The wall time the audits added to the session: the epochs' waits plus the tail."""
        return sum(self.added_by_epoch().values()) + self.tail_s

    def add(self, epoch: int, out: dict[str, Any], stratum: str, seconds: float, **run: Any) -> None:
        """One audit's result (``audit_task``'s dict) of window ``epoch``; ``run``: where and when it ran
        (server, start, end, placed: the epoch it ran beside, kind: idle, charged or tail)."""
        self.seconds += seconds
        ts = int(out["timestamp"])
        if out.get("fscore") is None:  # an audit that failed: the task stays unaudited
            self.failed.append({"epoch": epoch, "timestamp": ts, "reason": out.get("reason"), **run})
            return
        self.audited[ts] = float(out["fscore"])
        self.entries.append(
            {
                "epoch": epoch,
                "timestamp": ts,
                "stratum": stratum,
                "predicted": self.predicted.get(ts),
                "fscore": float(out["fscore"]),
                "audit_cloud": out.get("cloud"),
                "seconds": seconds,
                **run,
            }
        )

    def estimate(self, ids: list[int] | None = None, *, fpc: bool = True) -> Any:
        from edgerecon.models.audit import difference_estimate

        keep = set(self.predicted) if ids is None else set(ids)
        pred = {i: v for i, v in self.predicted.items() if i in keep}
        if ids is not None:  # a window: its predictions, the residuals of every audit so far
            return _window_estimate(pred, self.strata, self.predicted, self.audited)
        return difference_estimate(
            pred, self.strata, {i: q for i, q in self.audited.items() if i in keep}, fpc=fpc
        )

    def summary(self, A: float, total_time_s: float | None) -> dict[str, Any]:
        """The report's ``audit`` section: the session's long-term estimate, its 95 % interval, the audits
        (placed in idle time, charged to the budget, dropped), the wall time they added and its share of
        the session's (``audit_share_of_time``), and whether the interval holds A."""
        import dataclasses

        e = self.estimate()
        added = self.added_s()
        share = None if not total_time_s else added / total_time_s
        kinds = [str(x.get("kind")) for x in self.entries + self.failed]
        return {
            "estimator": "difference (model prediction + stratified mean audit residual), docs/audit.md",
            "estimated_long_term_quality": e.mean,
            "se": e.se,
            "interval": None if e.low is None else [e.low, e.high],
            "confidence": e.confidence,
            "df": e.df,
            "predicted_long_term_quality": e.predicted_mean if e.tasks else None,
            "interval_holds_A": None if e.low is None else bool(e.low <= A <= e.high),
            "audits": len(self.entries),
            "audits_failed": self.failed,
            "audit_seconds": self.seconds,
            "audit_added_s": added,
            "audit_share_of_time": share,
            "audits_idle": kinds.count("idle"),
            "audits_charged": kinds.count("charged") + kinds.count("tail"),
            "audits_dropped": self.dropped,
            "added_by_epoch": {str(k): v for k, v in self.added_by_epoch().items()},
            "tail_s": self.tail_s,
            "placed_by_epoch": {str(k): v for k, v in sorted(self.placed.items())},
            "share": self.share,
            "pi": self.pi,
            "budget": self.budget,
            "idle_expected": self.idle_expected,
            "charged_predicted_s": self.charged_s,
            "audit_task_s": self.audit_task_s,
            "session_time_estimate_s": self.session_estimate_s,
            "seed": self.seed,
            "tasks": e.tasks,
            "strata": [dataclasses.asdict(s) for s in e.strata],
            "entries": self.entries,
        }


def _window_estimate(
    pred: dict[int, float], strata: dict[int, str], all_pred: dict[int, float], audited: dict[int, float]
) -> dict[str, Any]:
    """A window's model-assisted estimate: its predictions plus, per stratum, the mean residual of every
    audit of the session so far (a window rarely holds an audit of its own), se from those residuals (no
    finite-population factor: they come from other windows)."""
    import math

    import numpy as np

    n = len(pred)
    if n == 0:
        return {"estimate": None, "se": None}
    mean, var = sum(pred.values()) / n, 0.0
    allres = [q - all_pred[i] for i, q in audited.items() if i in all_pred]
    for h in ("selected", "skipped"):
        ids = [i for i in pred if strata.get(i) == h]
        if not ids:
            continue
        res = [q - all_pred[i] for i, q in audited.items() if strata.get(i) == h and i in all_pred]
        use = res if res else allres
        if not use:
            return {"estimate": None, "se": None}
        w = len(ids) / n
        mean += w * float(np.mean(use))
        var += w * w * (float(np.var(use, ddof=1)) / len(use) if len(use) >= 2 else math.nan)
    return {"estimate": min(1.0, max(0.0, mean)), "se": None if math.isnan(var) else math.sqrt(var)}
