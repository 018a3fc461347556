"""Report: plots (PNG) and the Markdown summary of report.json."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

METHOD_LABELS = {"rl": "RL (float)", "rl_int8": "RL (int8 firmware)", "threshold": "Threshold",
                 "inverse_time": "Inverse time"}
PAPER_TABLE_V = {"local_fault": (0.077, 0.0026), "backup": (0.096, 0.0), "remote_fault": (0.038, 0.0008),
                 "no_fault": (0.018, 0.0)}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    """Write a figure atomically (temporary name, then rename) and release it."""
    import matplotlib.pyplot as plt

    tmp = Path(path).with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def plot_current_pdfs(study: dict, pickups: dict, path: Path, relays) -> None:
    """Pre-fault and post-fault current pdfs of ``relays`` with the threshold pickup (the paper's Fig. 3d)."""
    plt = _plt()
    relays = [r for r in relays if r in study]
    fig, axes = plt.subplots(1, len(relays), figsize=(5.2 * len(relays), 3.6), squeeze=False)
    for ax, r in zip(axes[0], relays, strict=True):
        pre, post = study[r]["pre_a"], study[r]["post_a"]
        bins = np.logspace(np.log10(max(min(pre.min(), post.min()), 1e-2)), np.log10(max(pre.max(), post.max())), 60)
        ax.hist(pre, bins=bins, density=True, alpha=0.6, label="pre-fault (load)")
        ax.hist(post, bins=bins, density=True, alpha=0.6, label="post-fault")
        ax.axvline(pickups[r], color="k", ls="--", label=f"pickup {pickups[r]:.1f} A")
        ax.set_xscale("log")
        ax.set_xlabel("largest phase current (A)")
        ax.set_title(f"{r}: current distributions ({len(pre)} local-fault episodes)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_robustness(rob: dict, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 3.6))
    for ax, (sweep, title) in zip(axes, (("peak_load", "Peak load above the training maximum"),
                                         ("mean_load", "Mean load increase")), strict=True):
        d = rob[sweep]
        x = d["increase_pct"]
        for m in METHOD_LABELS:
            if m in d:
                ci = np.array(d["ci"][m])
                ax.plot(x, d[m], marker="o", label=METHOD_LABELS[m])
                ax.fill_between(x, ci[:, 0], ci[:, 1], alpha=0.15)
        ax.set_xlabel("load increase (%)")
        ax.set_ylabel("failure rate")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_response_histograms(samples: dict, path: Path) -> None:
    """Inception -> trip command (ms) by method and role."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 3.6))
    for ax, role in zip(axes, ("primary", "backup"), strict=True):
        for m, label in METHOD_LABELS.items():
            x = samples.get(m, {}).get(role)
            if x is not None and len(x):
                ax.hist(x, bins=np.logspace(0, 4, 60), alpha=0.55, label=f"{label} (n={len(x)})")
        ax.set_xscale("log")
        ax.set_xlabel("inception -> trip command (ms)")
        ax.set_title(f"{role} response time")
        ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def plot_bus_response(resp: dict, path: Path) -> None:
    """Over the CAN bus: inception -> trip frame on the bus, and -> breaker reported open (ms), by role
    (``emulator.recorder.response_ms``)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 3.6))
    for ax, role in zip(axes, ("primary", "backup"), strict=True):
        for key, label in (("trip_frame", "trip frame end"), ("breaker_open", "breaker status 'open'")):
            x = resp.get(role, {}).get(key, [])
            if len(x):
                ax.hist(x, bins=np.logspace(0, 3.5, 60), alpha=0.55, label=f"{label} (n={len(x)})")
        ax.set_xscale("log")
        ax.set_xlabel("inception -> frame on the bus (ms)")
        ax.set_title(f"{role}: int8 firmware over CAN")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def emulator_lines(e: dict) -> list[str]:
    """The report's emulator section (the ``emulator`` object of ``nestrelay emulate``)."""
    a = e["agreement"] or {"episodes_equal": "-", "episodes_compared": "-"}
    lines = ["## The int8 firmware on a CAN bus (emulator)", "",
             f"{e['episodes']} episodes of Table V's draw (seed {e['seed']}) on the {e['bus']} bus, {e['clock']} "
             f"clock, {e['can']['bitrate'] // 1000} kbit/s; every relay runs the whole C firmware on the plant's "
             f"samples and trips its breaker by authenticated frames. Trips equal to `evaluate`'s rl_int8 in "
             f"{a['episodes_equal']} of {a['episodes_compared']} episodes; realtime factor {e['realtime_factor']}.",
             "", "| class | episodes | failure rate [95% CI] | faults | cleared by primary | by backup | uncleared "
             "| beyond protection | spurious trips |", "|---|---|---|---|---|---|---|---|---|"]
    for c, d in e["classes"].items():
        rate = f"{_pct(d['rate'])} [{_pct(d['ci'][0])}, {_pct(d['ci'][1])}]" if "rate" in d else "-"
        lines.append(f"| {c} | {d['n']} | {rate} | "
                     f"{d['faults']} | {d['cleared_primary']} | {d['cleared_backup']} | {d['uncleared']} | "
                     f"{d['faults_beyond_protection']} | {d['spurious_trips']} |")
    lines += ["", "| role | inception -> trip frame (median / p95 / max, ms) | -> breaker open reported | n |",
              "|---|---|---|---|"]
    for role, d in e["response_time_ms"].items():
        o = d["to_breaker_open"]
        lines.append(f"| {role} | {d['median']} / {d['p95']} / {d['max']} | {o['median']} / {o['p95']} / {o['max']} "
                     f"| {d['n']} |")
    can = e["can"]
    lat = ", ".join(f"{k} {v['median']} ({v['max']})" for k, v in can["frame_latency_ms"].items())
    lines += ["", f"CAN: {can['frames']} frames, bus load {100 * (can['bus_load'] or 0):.2f}%, frame latency "
              f"queue -> end, median (max) ms: {lat}; rejected {can['rejected']}; unauthorized breaker operations "
              f"{e['unauthorized_breaker_operations']}."]
    if "log_agrees" in e:
        lines.append(f"Response times read from the candump log alone equal the emulator's: {e['log_agrees']}.")
    lines.append("")
    return lines


def injection_lines(c: dict) -> list[str]:
    """The report's injection campaign (``nestrelay.emulation.run_campaign``): one row per injection."""
    classes = " and ".join(x.replace("_", " ") for x in c["classes"])
    lines = ["## Fault and attack injection (emulator)", "",
             f"One emulator run per injection on the same {c['episodes_per_class']} episodes per class ({classes}, "
             f"seed {c['seed']}). Every fault is counted once: faults = cleared by primary + by backup + uncleared "
             "+ beyond protection (every breaker able to clear it stuck). Clearing time: inception to the breaker "
             "that cleared it open. Rejected: trip frames the breakers dropped, by kind.", "",
             "| injection | episodes | faults | cleared by primary | by backup | uncleared | beyond protection | "
             "spurious trips | unauthorized breaker operations | clearing time median / p95 / max (ms) | "
             "rejected mac / replay / stale / malformed |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in c["rows"]:
        t, rej = r["clearing_time_ms"], r["rejected"]
        lines.append(f"| `{r['inject']}` | {r['episodes']} | {r['faults']} | {r['cleared_primary']} | "
                     f"{r['cleared_backup']} | {r['uncleared']} | {r['faults_beyond_protection']} | "
                     f"{r['spurious_trips']} | {r['unauthorized_breaker_operations']} | {t['median']} / {t['p95']} / "
                     f"{t['max']} | {rej['mac']} / {rej['replay']} / {rej['stale']} / {rej['malformed']} |")
    for r in c["rows"]:
        if "trip_frame_delay_ms" in r:
            d = r["trip_frame_delay_ms"]
            lines += ["", f"Under `{r['inject']}` a trip frame waited for the bus (queued -> its transmission "
                          f"starts) median {d['median']} ms, p95 {d['p95']}, max {d['max']} (n {d['n']})."]
    lines.append("")
    return lines


def plot_learning_curves(curves: dict, path: Path, seeds: list[int], relays) -> None:
    """Episodic reward and failure rate of ``relays[0]`` and the reward of ``relays[1]``."""
    plt = _plt()
    first, second = relays
    panels = [(first, "reward", f"{first}: episodic reward"), (first, "failure_rate", f"{first}: failure rate"),
              (second, "reward", f"{second}: episodic reward")]
    panels = [p for p in panels if p[0] in curves]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6), squeeze=False)
    for ax, (relay, what, title) in zip(axes[0], panels, strict=True):
        c = curves[relay]
        mean, std = np.array(c[f"{what}_mean"]), np.array(c[f"{what}_std"])
        if what == "reward":  # episodic rewards differ by scenario class: a 10-episode moving average
            w = min(10, len(mean))
            mean, std = (np.convolve(v, np.ones(w) / w, mode="valid") for v in (mean, std))
            x = np.arange(len(mean)) + w
            title += f" ({w}-episode moving average)"
        else:
            x = np.arange(len(mean)) + c["failure_rate_window"]
        ax.plot(x, mean, lw=1.6)
        ax.fill_between(x, mean - std, mean + std, alpha=0.25)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("episode")
        ax.grid(alpha=0.3)
    fig.suptitle(f"nested double DQN, {len(seeds)} seed(s) {seeds[0]}..{seeds[-1]}: mean +- std", fontsize=9)
    fig.tight_layout()
    _save(fig, path)


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.2f}%"


def episode_line(r: dict) -> str:
    """One listed episode (``trainer.evaluate.episode_row``) in a line."""
    due = f" (due: {r['relay']})" if "relay" in r else ""
    return (f"episode {r['episode']}{due}: {r['failures']}, {r['fault_type']} at {r['fault_at']}, "
            f"rf {r['rf_ohm']} ohm, fault at {r['fault_step']}, trips {r['trip_step']}")


def _failed_episodes(fr: dict, methods: list[str]) -> list[str]:
    """The learned relays' failed episodes that the evaluation listed, class by class."""
    lines = []
    for m in (m for m in ("rl", "rl_int8") if m in methods):
        rows = [(c, r) for c, row in fr.items() for r in row[m].get("listed", [])]
        if not rows:
            continue
        if m == "rl_int8" and "rl" in methods and all(row[m].get("listed") == row["rl"].get("listed")
                                                      for row in fr.values()):
            lines += ["", f"{METHOD_LABELS[m]}: the same failed episodes, with the same trips."]
        else:
            n = next(iter(fr.values()))[m]["n"]
            lines += ["", f"{METHOD_LABELS[m]}: the failed episodes listed (trips in samples, -1 none, relays in "
                      f"section order; `nestrelay diagnose --table --class C --episodes {n} --trace E --watch R` "
                      "replays one):", ""]
            lines += [f"- {c.replace('_', ' ')} {episode_line(r)}" for c, r in rows]
    return lines


def _episodes(rates: dict) -> str:
    """The episodes per class of a Table V row (class -> {n, ...}): "5000", or "5000/1000" where they differ."""
    return "/".join(str(n) for n in dict.fromkeys(r["n"] for r in rates.values()))


def markdown(report: dict) -> str:
    lines = ["# nestrelay report", ""]
    meta = report.get("meta", {})
    if meta:
        lines += [f"Config `{meta.get('config')}` (sha256 `{meta.get('config_sha256', '')[:12]}`), seed "
                  f"{meta.get('seed')}, feeder sha256 `{meta.get('feeder_sha256', '')[:12]}`, "
                  f"downstream relays {'frozen' if meta.get('freeze_trained') else 'kept training'} during "
                  f"nested training. Evaluation horizon {meta.get('horizon_cycles')} cycles "
                  f"({meta.get('horizon_ms')} ms) for every method.", ""]
    fr = report.get("failure_rates")
    if fr:
        methods = [m for m in METHOD_LABELS if m in next(iter(fr.values()))]
        per_class = _episodes({c: next(iter(row.values())) for c, row in fr.items()})
        cfg = f"`{Path(str(meta.get('config', '?'))).name}` ({meta.get('config_sha256', '')[:8]})"
        lines += ["## Failure rates (the paper's Table V)", "",
                  "Share of episodes failed, with 95% Wilson intervals; the seed is the training's (the "
                  "evaluation draws with seed + 100); the paper's published figures first.", "",
                  "| method | config (sha256) | seed | episodes per class | "
                  + " | ".join(c.replace("_", " ") for c in fr) + " |",
                  "|---|---|---|---|" + "---|" * len(fr)]
        for label, k in (("Paper: conventional threshold (published)", 0), ("Paper: RL (published)", 1)):
            lines.append(f"| {label} | - | - | - | " + " | ".join(_pct(PAPER_TABLE_V[c][k]) for c in fr) + " |")

        def cells(rates: dict) -> str:
            return " | ".join(f"{_pct(rates[c]['rate'])} [{_pct(rates[c]['ci'][0])}, {_pct(rates[c]['ci'][1])}]"
                              for c in fr)

        for row in report.get("compare", []):
            lines.append(f"| {row['label']} | `{Path(row['config']).name}` ({row['config_sha256'][:8]}) | "
                         f"{row['seed']} | {_episodes(row['failure_rates'])} | {cells(row['failure_rates'])} |")
        for m in methods:
            lines.append(f"| {METHOD_LABELS[m]} | {cfg} | {meta.get('seed')} | {per_class} | "
                         + cells({c: row[m] for c, row in fr.items()}) + " |")
        for row in report.get("compare", []):
            if "command" in row:   # a recorded run (docs/results/): how to measure it again
                at = f" at commit {row['commit']}" if "commit" in row else ""
                lines += ["", f"{row['label']}: recorded in `{row['file']}`{at} by `{row['command']}`."]
        lines += ["", "Per relay:", ""]
        for cname, row in fr.items():
            per = "; ".join(f"{METHOD_LABELS[m]}: "
                            + ", ".join(f"{r} {_pct(v)}" for r, v in row[m]["per_relay"].items()) for m in methods)
            lines.append(f"- {cname.replace('_', ' ')}: {per}")
        by_backstop = {c: {m: row[m]["backstop_trips"] for m in methods if row[m].get("backstop_trips")}
                       for c, row in fr.items()}
        if any(by_backstop.values()):
            lines += ["", "Episodes in which a relay's trip was its step backstop's (not its learned policy's): "
                      + "; ".join(f"{c.replace('_', ' ')} " + ", ".join(f"{METHOD_LABELS[m]} {n}" for m, n in d.items())
                                  for c, d in by_backstop.items() if d) + "."]
        lines += _failed_episodes(fr, methods)
        lines.append("")
    lf = report.get("level_floor")
    if lf and len(lf) > 1:
        parts = [f"{_pct(d['rate'])} [{_pct(d['ci'][0])}, {_pct(d['ci'][1])}] of the {c.replace('_', ' ')} episodes"
                 for c, d in lf.items() if c != "over_pct"]
        lines += [f"Level floor: in {' and '.join(parts)} the steady fault current at the relay due to trip is "
                  f"below {1 + lf['over_pct'] / 100:g} times its normal-operation peak. An overcurrent element "
                  f"that rides through the robustness sweep's +{lf['over_pct']:g}% load cannot see those "
                  "faults by their level: a floor under its failure rate.", ""]
    rt = report.get("response_time_ms")
    if rt:
        lines += ["## Response time (inception -> trip command, ms)", "",
                  "| method | role | median | p95 | max | n | to breaker open (median) |",
                  "|---|---|---|---|---|---|---|"]
        for m, roles in rt.items():
            for role, s in roles.items():
                lines.append(f"| {METHOD_LABELS.get(m, m)} | {role} | {s['median']} | {s['p95']} | {s['max']} | "
                             f"{s['n']} | {s['to_breaker_open']['median']} |")
        lines.append("")
        per = [(m, role, s["per_relay"]) for m, roles in rt.items() for role, s in roles.items() if s.get("per_relay")]
        if per:
            lines += ["Median (p95) by the relay due to trip, ms:", ""]
            lines += [f"- {METHOD_LABELS.get(m, m)}, {role}: "
                      + ", ".join(f"{r} {d['median']} ({d['p95']})" if d["n"] else f"{r} no trip"
                                  for r, d in rel.items()) for m, role, rel in per]
            lines.append("")
    rob = report.get("robustness")
    if rob:
        lines += ["## Robustness to load growth (R5 scenarios)", ""]
        for sweep, d in rob.items():
            methods = [m for m in METHOD_LABELS if m in d]
            lines += [f"{sweep.replace('_', ' ')} (n = {d['n']} per point):", "",
                      "| increase | " + " | ".join(METHOD_LABELS[m] for m in methods) + " |",
                      "|---|" + "---|" * len(methods)]
            for i, x in enumerate(d["increase_pct"]):
                lines.append(f"| +{x}% | " + " | ".join(_pct(d[m][i]) for m in methods) + " |")
            lines.append("")
            if "kinds" in d and d["increase_pct"]:
                top = d["increase_pct"][-1]
                lines.append(f"Failures at +{top}% by relay and kind:")
                lines.append("")
                for m in methods:
                    kinds = ", ".join(f"{k} {n}" for k, n in d["kinds"][m][-1].items())
                    lines.append(f"- {METHOD_LABELS[m]}: {kinds or 'none'}")
                lines.append("")
    sec = report.get("security")
    if sec:
        lines += ["## Security in normal operation", "", "| method | false trips per hour | simulated hours |",
                  "|---|---|---|"]
        for m, s in sec.items():
            lines.append(f"| {METHOD_LABELS.get(m, m)} | {s['false_trips_per_hour']} | {s['hours']} |")
        lines.append("")
    if report.get("emulator"):
        lines += emulator_lines(report["emulator"])
    if report.get("injection_campaign"):
        lines += injection_lines(report["injection_campaign"])
    tr = report.get("training")
    if tr:
        lines += ["## Training", "", f"Wall time {tr['wall_s']} s per seed, seeds {tr['seeds']}, "
                  f"freeze_trained = {tr['freeze_trained']}.", "",
                  "| relay | episodes to converge | final failure rate |", "|---|---|---|"]
        for r, d in tr["relays"].items():
            lines.append(f"| {r} | {d['episodes_to_converge']} | {_pct(d['final_failure_rate'])} |")
        lines.append("")
    ex = report.get("export")
    if ex:
        lines += ["## Export and firmware parity", "",
                  "| relay | C == reference | C == ORT | int8/float action agreement | same counter operation |",
                  "|---|---|---|---|---|"]
        for r, d in ex["relays"].items():
            op = d.get("int8_float_operation_agreement")
            lines.append(f"| {r} | {d['c_equals_reference']} | {d['c_equals_ort']} | "
                         f"{100 * d['int8_float_action_agreement']:.2f}% | "
                         f"{'-' if op is None else f'{100 * op:.2f}%'} |")
        lines += ["", "Same counter operation: countdown (0) and reset (10) on an idle counter both leave it "
                      "idle, so they count as one decision."]
        lines.append("")
    st = report.get("settings")
    if st:
        lines += ["## Baseline settings", "", "| relay | threshold pickup (A) | definite-time delay (samples) | "
                  "inverse-time pickup (A) | time dial |", "|---|---|---|---|---|"]
        for r in st["threshold"]["pickup_a"]:
            lines.append(f"| {r} | {st['threshold']['pickup_a'][r]} | {st['threshold']['delay_steps'][r]} | "
                         f"{st['inverse_time']['pickup_a'][r]} | {st['inverse_time']['time_dial'][r]} |")
        sup = st.get("rl", {})
        if sup.get("supervision_mult"):
            levels = ", ".join(f"{r} {a} A" for r, a in sup["supervision_a"].items())
            per = "".join(f", {r} {m} times" for r, m in sup.get("supervision_mult_relay", {}).items())
            lines += ["", f"RL overcurrent supervision ({sup['supervision_mult']} times the normal-operation "
                          f"peak{per}; below it the counter is held reset, `docs/relay_agent.md` section 4a): "
                          f"{levels}."]
            if sup.get("reset_interlock_mult"):
                rise = (f"once the current has risen to {sup['reset_interlock_rise']} times its average over "
                        f"{sup['reset_interlock_memory_cycles']} cycles (a step, not a load's drift), "
                        if sup.get("reset_interlock_rise") else "")
                volt = (f" under a voltage at or above {sup['reset_interlock_v_hold_pu']} pu, or rising by more "
                        f"than {sup['reset_interlock_v_rise_pu']} pu (a clearing, not the fault's DC swing)"
                        if sup.get("reset_interlock_v_hold_pu") else "")
                lines.append(f"Reset interlock: {rise}at or above {sup['reset_interlock_mult']} "
                             f"times that peak a reset is honoured only once the current has fallen below "
                             f"{sup['reset_interlock_rel']} times its value three samples back{volt}.")
            if sup.get("backstop_a"):
                where = ", ".join(f"{r} at or above {a} A after {sup['backstop_delay_cycles'][r]} cycles"
                                  for r, a in sup["backstop_a"].items())
                lines.append(f"Step backstop (a definite-time trip of the relay's own, beside the learned "
                             f"policy): where the current has risen to {sup['backstop_rise']} times its average "
                             f"over {sup['backstop_memory_cycles']} cycles and stays above {sup['backstop_drop']} "
                             f"times it: {where}.")
            if sup.get("decline_reset_rel"):
                where = ", ".join(f"{r} {x:g}" for r, x in sup["decline_reset_rel"].items())
                lines.append(f"Decline reset: a counting relay resets where its largest phase current has fallen "
                             f"below this ratio times its value three samples back: {where}.")
            if sup.get("monotone_countdown"):
                lines.append("Monotone countdown: a counting relay's set-counter action at or above the count still to "
                             f"run becomes a countdown, so an armed count is never held or extended: "
                             f"{', '.join(sup['monotone_countdown'])}.")
        lines.append("")
    bench = report.get("bench")
    if bench:
        lines += ["## Benchmarks (`nestrelay bench`)", ""]
        for name, r in bench.items():
            scalars = ", ".join(f"{k} {v}" for k, v in r.items() if isinstance(v, int | float | str))
            lines.append(f"- {name}: {scalars}")
        lines.append("")
    plots = report.get("plots")
    if plots:
        lines += ["## Plots", ""] + [f"- `{p}`" for p in plots] + [""]
    return "\n".join(lines)
