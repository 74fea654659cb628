"""Controller benchmark: the rows of the paper's Table 3, baseline and oracle, convergence (Figs. 14, 16),
prediction error (Fig. 20), P3 solve times and the GEKKO-versus-exact agreement.

Runs on the testbed profile (the embedded copy of testbed_profile.toml), 2000 tasks, seeds SEEDS, with the
exact solver for the bulk (GEKKO, arbitrated against exact every epoch, drives one full replay and is timed on
random instances); rows at DD speeds b = 10 and 20 tasks/s, where the DD is no longer the bound; Arb.V=3 on
short sessions (40 and 100 tasks) for the horizon-aware floor; Table 3's V order for Arb.V (V = 1 / 3 / 10 at
b = 5 and b = 20); ``baseline`` (measured-point r, corrected between epochs) on a profile 0.04 too optimistic.
Writes benchmarks/results/controller.json and controller_convergence.png, controller_prediction_error.png.
`python -m benchmarks controller`; `QUICK=1` runs one seed and fewer instances.
"""

from __future__ import annotations

import os
import statistics
import time
from dataclasses import replace
from typing import Any

from edgerecon.models.strategies import ControlledStrategy

from benchmarks.common import RESULTS, write_report

SEEDS = (0, 1, 2)
AS = (0.8, 0.85, 0.9)
VS = (1.0, 3.0, 10.0)
# the controlled strategies (models/strategies.py) in the row order of the paper's Table 3
CONTROLLED: tuple[ControlledStrategy, ...] = ("fixed", "arbitrary", "sequential")
TASKS = 2000
# A deliberately wrong prior (another scene) for the cold-start run: shows the weight updates learning.
COLD_W = (50.0, 150.0, 0.1)
COLD_J = (0.4, 20.0, 0.6)

# Table 3 of the paper (total reconstruction time s, executed tasks, mean r, |A-hat - A|); Arb.V=10 at
# A = 0.85 has no time in the paper. Only these (A, V) pairs were published.
PAPER_TABLE3 = {
    ("0.8", 3, "fixed"): (442, 188, 0.63, 0.0),
    ("0.8", 3, "arbitrary"): (345, 131, 0.69, 0.0018),
    ("0.8", 3, "sequential"): (305, 150, 0.66, 0.0),
    ("0.8", 10, "fixed"): (401, 135, 0.66, 0.0),
    ("0.8", 10, "arbitrary"): (337, 177, 0.59, 0.0046),
    ("0.8", 10, "sequential"): (266, 134, 0.65, 0.0029),
    ("0.85", 3, "fixed"): (597, 257, 0.80, 0.0052),
    ("0.85", 3, "arbitrary"): (514, 255, 0.81, 0.0063),
    ("0.85", 3, "sequential"): (553, 272, 0.78, 0.0024),
    ("0.85", 10, "fixed"): (495, 209, 0.78, 0.0148),
    ("0.85", 10, "arbitrary"): (None, 148, 0.78, 0.0176),
    ("0.85", 10, "sequential"): (441, 207, 0.76, 0.0135),
    ("0.9", 1, "fixed"): (1805, 958, 0.82, 0.0050),
    ("0.9", 1, "arbitrary"): (1481, 650, 0.92, 0.0091),
    ("0.9", 1, "sequential"): (1677, 849, 0.84, 0.0080),
    ("0.9", 3, "fixed"): (1192, 559, 0.86, 0.0161),
    ("0.9", 3, "arbitrary"): (718, 321, 0.89, 0.0375),
    ("0.9", 3, "sequential"): (1188, 606, 0.84, 0.0143),
    ("0.9", 10, "fixed"): (702, 306, 0.85, 0.0432),
    ("0.9", 10, "arbitrary"): (562, 252, 0.85, 0.0511),
    ("0.9", 10, "sequential"): (707, 346, 0.81, 0.0379),
}


def _workload(pf: dict, seed: int, b: float | None = None):
    from edgerecon.models.simulation.workloads import TestbedWorkload

    return TestbedWorkload.from_profile(pf, b=pf["b"] if b is None else b, n_tasks=TASKS, seed=seed)


def _mean(rs: list, key: str) -> float:
    return float(statistics.fmean(getattr(r, key) for r in rs))


def _row(strategy: str, A: float, V: float, rs: list) -> dict[str, Any]:
    from edgerecon.models.controller import converged_epoch

    paper = PAPER_TABLE3.get((f"{A:g}", int(V), strategy))
    return {
        "strategy": strategy,
        "A": A,
        "V": V,
        "total_time_s": _mean(rs, "total_time_s"),
        "profiling_s": _mean(rs, "profiling_s"),
        "executed_tasks": _mean(rs, "executed_tasks"),
        "mean_r": _mean(rs, "mean_r"),
        "long_term_quality": _mean(rs, "long_term_quality"),
        "abs_quality_gap": _mean(rs, "abs_quality_gap"),
        "max_abs_quality_gap": max(r.abs_quality_gap for r in rs),
        "idle_server_s": _mean(rs, "idle_server_s"),
        "idle_dd_s": _mean(rs, "idle_dd_s"),
        "epochs": _mean(rs, "epochs"),
        "seeds": len(rs),
        "per_seed_time_s": [r.total_time_s for r in rs],
        "converged_epoch_per_seed": [
            converged_epoch(r.records, A) if strategy in CONTROLLED else None for r in rs
        ],
        "paper": None
        if paper is None
        else dict(zip(("total_time_s", "executed_tasks", "mean_r", "abs_quality_gap"), paper, strict=True)),
    }


def _table(pf: dict, seeds: tuple[int, ...], b: float | None, combos) -> tuple[list, dict, dict, dict, dict]:
    from edgerecon.models.controller import config_for
    from edgerecon.models.simulation.replay import replay

    rows, base, orac, trad = [], {}, {}, {}
    keep: dict[tuple, Any] = {}
    for A in AS:
        for V in VS:
            if (A, V) not in combos:
                continue
            for s in CONTROLLED:
                rs = [replay(_workload(pf, sd, b), s, config_for(pf, A, V, "exact", 50)) for sd in seeds]
                rows.append(_row(s, A, V, rs))
                keep[(s, A, V)] = rs[0]
                print(
                    f"  {s:10s} A={A:<4} V={V:<4} {rows[-1]['total_time_s']:7.1f} s  "
                    f"gap {rows[-1]['abs_quality_gap']:.4f}",
                    flush=True,
                )
        cfg = config_for(pf, A, 3.0, "exact", 50)
        for name, out in (("baseline", base), ("oracle", orac), ("traditional", trad)):
            rs = [replay(_workload(pf, sd, b), name, cfg) for sd in seeds]
            out[f"{A:g}"] = _mean(rs, "total_time_s")
            out[f"{A:g}_detail"] = _row(name, A, 3.0, rs)
    return rows, base, orac, trad, keep


def _plots(keep: dict, extra: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for s in ("fixed", "arbitrary"):
        r = keep[(s, 0.85, 3.0)]
        axes[0].plot(*zip(*r.convergence, strict=True), label=f"{s}.V=3")
    for V in VS:
        r = keep[("arbitrary", 0.85, V)]
        axes[1].plot(*zip(*r.convergence, strict=True), label=f"Arb.V={V:g}")
    for ax, title in zip(axes, ("window strategies (Fig. 14)", "balance factor V (Fig. 16)"), strict=True):
        ax.axhline(0.85, color="k", lw=0.8, ls="--")
        ax.axhspan(0.84, 0.86, color="0.9")
        ax.set_ylim(0.6, 1.0)
        ax.set_xlabel("simulated time (s)")
        ax.set_ylabel("long-term quality A-hat")
        ax.set_title(title)
        ax.legend()
    fig.tight_layout()
    p1 = RESULTS / "controller_convergence.png"
    fig.savefig(p1, dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 4))
    for s in CONTROLLED:
        r = keep[(s, 0.85, 3.0)]
        ax.plot(range(1, len(r.prediction_error) + 1), r.prediction_error, label=f"{s}.V=3", lw=1)
    for s, r in extra.items():
        ax.plot(
            range(1, len(r.prediction_error) + 1),
            r.prediction_error,
            ls=":",
            lw=1.2,
            label=f"{s}.V=3, cold start",
        )
    ax.set_xlabel("epoch")
    ax.set_ylabel("|a_expected - a_observed|")
    ax.set_title("quality prediction error (Fig. 20), A=0.85")
    ax.legend()
    fig.tight_layout()
    p2 = RESULTS / "controller_prediction_error.png"
    fig.savefig(p2, dpi=110)
    plt.close(fig)
    return [p1.name, p2.name]


def _short_sessions(pf: dict) -> dict:
    """|A-hat - A| of Arb.V=3 on 40- and 100-task sessions (seeds 0-3) and the epoch it converged."""
    from edgerecon.models.controller import config_for, converged_epoch
    from edgerecon.models.simulation.replay import replay
    from edgerecon.models.simulation.workloads import TestbedWorkload

    out: dict[str, Any] = {}
    for A in AS:
        for n in (40, 100):
            rs = []
            for sd in range(4):
                wl = TestbedWorkload.from_profile(pf, n_tasks=n, seed=sd)
                r = replay(wl, "arbitrary", config_for(pf, A, 3.0, "exact", 50))
                rs.append(
                    {
                        "seed": sd,
                        "abs_quality_gap": r.abs_quality_gap,
                        "epochs": r.epochs,
                        "converged_epoch": converged_epoch(r.records, A),
                        "total_time_s": r.total_time_s,
                    }
                )
            out[f"A{A:g}_N{n}"] = {"max_abs_quality_gap": max(x["abs_quality_gap"] for x in rs), "runs": rs}
    return out


def _v_order(pf: dict, seeds: tuple[int, ...], rows: list[dict]) -> dict:
    """Table 3's V order: Arb.V's mean time for V = 1 / 3 / 10 per A, at the profile's DD speed (the rows)
    and at b = 20 (the servers the bound), each with its largest |A-hat - A| and whether the time falls
    with V as in the paper (V = 1 > 3 > 10)."""
    from edgerecon.models.controller import config_for
    from edgerecon.models.simulation.replay import replay

    by = {(r["A"], r["V"]): r for r in rows if r["strategy"] == "arbitrary"}
    out: dict[str, Any] = {}
    for b in (None, 20.0):
        for A in AS:
            t, g = [], []
            for V in VS:
                if b is None:
                    t.append(by[(A, V)]["total_time_s"])
                    g.append(by[(A, V)]["max_abs_quality_gap"])
                    continue
                rs = [
                    replay(_workload(pf, sd, b), "arbitrary", config_for(pf, A, V, "exact", 50))
                    for sd in seeds
                ]
                t.append(_mean(rs, "total_time_s"))
                g.append(max(r.abs_quality_gap for r in rs))
            paper = [PAPER_TABLE3.get((f"{A:g}", int(V), "arbitrary"), (None,))[0] for V in VS]
            out[f"b{pf['b'] if b is None else b:g}_A{A:g}"] = {
                "V": list(VS),
                "total_time_s": t,
                "max_abs_quality_gap": g,
                "all_within_0.01": all(x <= 0.01 for x in g),
                "ordered_like_table3": t[0] > t[1] > t[2],
                "V1_over_V10": t[0] / t[2],
                "paper_total_time_s": paper,
            }
    return out


def _biased_baseline(pf: dict, seeds: tuple[int, ...]) -> dict:
    """``baseline`` when the quality profile flatters the scene by 0.04 (the issue-22 capture: measured
    0.809 where the fit read 0.849): the fixed measured-point r alone and with the between-epoch
    correction."""
    from edgerecon.models.controller import config_for
    from edgerecon.models.curves import quality_vs_ratio
    from edgerecon.models.simulation.replay import replay

    rs = [0.2, 0.35, 0.5, 0.7]
    pts = ([*rs, 1.0], [float(quality_vs_ratio(r, pf["f"])) + 0.04 for r in rs] + [1.0])
    out: dict[str, Any] = {}
    for A in AS:
        row = {}
        for name, corr in (("uncorrected", False), ("corrected", True)):
            res = [
                replay(
                    _workload(pf, sd),
                    "baseline",
                    config_for(pf, A, 3.0, "exact", 50),
                    quality_points=pts,
                    correct_baseline=corr,
                )
                for sd in seeds
            ]
            row[name] = {
                "total_time_s": _mean(res, "total_time_s"),
                "long_term_quality": _mean(res, "long_term_quality"),
                "max_abs_quality_gap": max(r.abs_quality_gap for r in res),
                "mean_r": _mean(res, "mean_r"),
            }
        out[f"{A:g}"] = row
    return out


def _quarters(errs: list[float]) -> list[float]:
    """Mean prediction error over each quarter of the epochs."""
    k = max(1, len(errs) // 4)
    return [float(statistics.fmean(errs[i * k : (i + 1) * k] or errs[-k:])) for i in range(4)]


def _plain(d: dict) -> dict:
    return {k: v for k, v in d.items() if not k.endswith("_detail")}


def main() -> None:
    from edgerecon.models.controller import config_for
    from edgerecon.models.simulation.instances import agreement
    from edgerecon.models.simulation.replay import replay
    from edgerecon.models.testbed import authors_testbed

    quick = bool(os.environ.get("QUICK"))
    seeds = SEEDS[:1] if quick else SEEDS
    pf = authors_testbed()
    t0 = time.perf_counter()
    all_pairs = {(A, V) for A in AS for V in VS}
    print("Table 3 rows, b = 5 tasks/s (profile)", flush=True)
    rows, base, orac, trad, keep = _table(pf, seeds, None, all_pairs)
    sens = {}
    for b in (10.0, 20.0):
        print(f"sensitivity: DD at b = {b:g} tasks/s", flush=True)
        rb, bb, ob, _, _ = _table(pf, seeds, b, {(A, 3.0) for A in AS})
        sens[f"{b:g}"] = {"rows": rb, "baseline_time_s": _plain(bb), "oracle_time_s": _plain(ob)}
    print("cold start: wrong prior weights, no initial profiling (Fig. 20)", flush=True)
    cold_cfg = replace(config_for(pf, 0.85, 3.0, "exact", 50), w0=COLD_W, j0=COLD_J)
    cold = {s: replay(_workload(pf, 0), s, cold_cfg, initial_profile=False) for s in ("fixed", "arbitrary")}
    print("short sessions: Arb.V=3, 40 and 100 tasks, seeds 0-3 (horizon-aware floor)", flush=True)
    short = _short_sessions(pf)
    print("GEKKO-driven replay (A=0.85, V=3, arbitrary, seed 0; GEKKO and exact every epoch)", flush=True)
    g = replay(_workload(pf, 0), "arbitrary", config_for(pf, 0.85, 3.0, "gekko", 50))
    fallbacks = sum(1 for r in g.records if r["plan_solve"]["fallback"])
    wins = {"gekko": 0, "exact": 0, "tie": 0}
    for r in g.records:
        for k in ("plan_solve", "assign_solve"):
            if r[k]["winner"]:
                wins[r[k]["winner"]] += 1
    time_err = [abs(r["Z_assigned"] - r["alpha_s"]) / r["alpha_s"] for r in g.records if r["alpha_s"] > 0]
    e = keep[("arbitrary", 0.85, 3.0)]
    exact_ms = [ms for r in keep.values() for ms in r.solve_ms]
    # P3 without the server cap gives APOPT integer ranges 0..X: GEKKO is much slower (seconds on K >= 4),
    # so fewer and smaller instances than before the change (300 at K = 1..5)
    n_inst = 20 if quick else 60
    print(f"GEKKO vs exact on {n_inst} random instances", flush=True)
    ag = agreement(n_inst, seed=7, k_range=(1, 3))

    def ratio(a: float, b: float) -> float:
        return 1.0 - a / b

    by = {(r["strategy"], r["A"], r["V"]): r for r in rows}
    print("Table 3's V order (Arb.V, b = 5 rows and b = 20)", flush=True)
    v_order = _v_order(pf, seeds, rows)
    print("baseline on a profile 0.04 too optimistic: uncorrected vs corrected", flush=True)
    biased = _biased_baseline(pf, seeds)
    summary = {
        f"{A:g}": {
            "arbitrary_over_baseline_V3": by[("arbitrary", A, 3.0)]["total_time_s"] / base[f"{A:g}"],
            "arbitrary_max_abs_quality_gap_V3": by[("arbitrary", A, 3.0)]["max_abs_quality_gap"],
            "baseline_max_abs_quality_gap": base[f"{A:g}_detail"]["max_abs_quality_gap"],
            "both_within_0.01": by[("arbitrary", A, 3.0)]["max_abs_quality_gap"] <= 0.01
            and base[f"{A:g}_detail"]["max_abs_quality_gap"] <= 0.01,
            "arbitrary_vs_fixed_time_reduction_V3": ratio(
                by[("arbitrary", A, 3.0)]["total_time_s"], by[("fixed", A, 3.0)]["total_time_s"]
            ),
            "arbitrary_vs_baseline_time_reduction_V3": ratio(
                by[("arbitrary", A, 3.0)]["total_time_s"], base[f"{A:g}"]
            ),
            "arbitrary_vs_sequential_time_reduction_V3": ratio(
                by[("arbitrary", A, 3.0)]["total_time_s"],
                by[("sequential", A, 3.0)]["total_time_s"] + by[("sequential", A, 3.0)]["profiling_s"],
            ),
            "arbitrary_over_oracle_V3": by[("arbitrary", A, 3.0)]["total_time_s"] / orac[f"{A:g}"],
        }
        for A in AS
    }
    report = {
        "workload": {
            "kind": "testbed profile + Walk-like drift (models/simulation/workloads.py)",
            "tasks": TASKS,
            "seeds": list(seeds),
            "dd_tasks_per_s": pf["b"],
            "delta_s": 10.0,
            "method": "exact",
        },
        "rows": rows,
        "baseline_time_s": _plain(base),
        "oracle_time_s": _plain(orac),
        "traditional_time_s": _plain(trad),
        "reference_rows": [v for d in (base, orac, trad) for k, v in d.items() if k.endswith("_detail")],
        "summary": summary,
        "dd_speed_sensitivity_V3": sens,
        "cold_start_A085_V3": {
            "prior": {"w0": COLD_W, "j0": COLD_J},
            **{
                s: {
                    "total_time_s": r.total_time_s,
                    "abs_quality_gap": r.abs_quality_gap,
                    "prediction_error_quarters": _quarters(r.prediction_error),
                }
                for s, r in cold.items()
            },
        },
        "solve_ms": {
            "exact": float(statistics.median(exact_ms)),
            "gekko": float(statistics.median(g.solve_ms)),
            "exact_random_instances": float(statistics.median(ag.exact_ms)),
            "gekko_random_instances": float(statistics.median(ag.gekko_ms)),
        },
        "gekko_replay": {
            "total_time_s": g.total_time_s,
            "abs_quality_gap": g.abs_quality_gap,
            "executed_tasks": g.executed_tasks,
            "epochs": g.epochs,
            "fallbacks_to_exact": fallbacks,
            "solver_wins": wins,
            "gekko_solve_ms_median": float(
                statistics.median(
                    r["plan_solve"]["solve_ms_gekko"] for r in g.records if r["plan_solve"]["solve_ms_gekko"]
                )
            ),
            "epoch_time_prediction_median_rel_error": float(statistics.median(time_err))
            if time_err
            else None,
            "exact_total_time_s": e.total_time_s,
            "exact_abs_quality_gap": e.abs_quality_gap,
        },
        "gekko_vs_exact": {
            "instances": ag.instances,
            "within_0.1pct": ag.within,
            "worse": ag.worse,
            "better": ag.better,
            "failed": ag.failed,
            "max_rel_gap": ag.max_gap,
            "k_range": [1, 3],
        },
        "short_sessions_arbitrary_V3": short,
        "table3_V_order_arbitrary": v_order,
        "baseline_on_an_optimistic_profile": biased,
        "prediction_error_quarters_A085_V3": {
            s: _quarters(keep[(s, 0.85, 3.0)].prediction_error) for s in CONTROLLED
        },
        "plots": _plots(keep, cold),
        "wall_s": time.perf_counter() - t0,
    }
    write_report("controller", report)


if __name__ == "__main__":
    main()
