"""Which quality the controller observes: F-scores against references, or the held-out-view proxy.

The paper's controller (Sec. 4.2, 5.4) observes the F-score of every task against a reference cloud. In the
field there is none: with ``quality_signal="proxy"`` (the default, ``"auto"``, when a session has no
references) the controller observes the leave-one-camera-out score of ``tasks.recon.holdout`` instead, and its
F(r) profile and initial S(d)/A(d) (Sec. 5.2) are measured with the same score. That score has no absolute
scale (its level follows the rig and the method): A is read relative to the session's own best
(``observed_target``). ``"none"`` runs blind (the controller plans on its expected quality).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

QualitySignal = Literal["auto", "reference", "proxy", "none"]
QUALITY_SIGNALS: tuple[str, ...] = ("auto", "reference", "proxy", "none")


def resolve_signal(requested: str, has_reference: bool) -> str:
    """The signal a run observes: ``requested``, with "auto" -> "reference" when the session has
    references, else "proxy". Asking for references that do not exist is an error."""
    if requested not in QUALITY_SIGNALS:
        raise ValueError(f"quality_signal={requested!r} but expected one of {QUALITY_SIGNALS}")
    if requested == "auto":
        return "reference" if has_reference else "proxy"
    if requested == "reference" and not has_reference:
        raise ValueError(
            "quality_signal='reference' but the session has no reference clouds: run "
            "`edgerecon gold` first, or use quality_signal='proxy' (held-out views)"
        )
    return requested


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
    signal: str, sess: Any, tau: float | None, ref_dir: Path | None
) -> Callable[[int, dict[str, Any]], float | None]:
    """score(timestamp, record) of one reconstructed task under ``signal``: its F-score against its
    reference, or its recorded held-out-view score (None when the record has none)."""
    if signal == "proxy":
        return lambda _ts, rec: record_proxy(rec)
    from edgerecon.tasks.quality import fscore, reference_cloud

    distance = _fscore_tau(tau)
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
