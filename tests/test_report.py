"""The Markdown report renders every section of a report.json-shaped object."""

from nestrelay.report import markdown

STAT = {"median": 4.2, "p95": 7.3, "max": 9.4, "n": 10, "to_breaker_open": {"median": 4.2, "p95": 7.3, "max": 9.4,
                                                                             "n": 10}}
ROW = {"rate": 0.01, "ci": [0.001, 0.05], "n": 100, "per_relay": {"R1": 0.0, "R5": 0.02}}
REPORT = {
    "meta": {"config": "configs/quick.toml", "config_sha256": "ab" * 32, "seed": 0, "feeder_sha256": "cd" * 32,
             "freeze_trained": True, "horizon_cycles": 120, "horizon_ms": 2000.0},
    "failure_rates": {c: {"rl": ROW, "threshold": ROW} for c in ("local_fault", "backup", "remote_fault", "no_fault")},
    "level_floor": {"over_pct": 15.0, "local_fault": {**ROW, "rate": 0.0032}, "backup": {**ROW, "rate": 0.007}},
    "response_time_ms": {"rl": {"primary": {**STAT, "per_relay": {"R1": STAT, "R5": {**STAT, "median": 5.2},
                                                                  "R4": {**STAT, "n": 0}}},
                                "backup": STAT}},
    "robustness": {s: {"increase_pct": [0, 15], "rl": [0.0, 0.01], "threshold": [0.1, 0.5],
                       "ci": {"rl": [[0, 0.1], [0, 0.1]], "threshold": [[0, 0.2], [0.3, 0.7]]},
                       "kinds": {"rl": [{}, {"R1 FP_NO_FAULT": 1}], "threshold": [{}, {}]}, "n": 30}
                   for s in ("peak_load", "mean_load")},
    "security": {"rl": {"false_trips_per_hour": 0.0, "hours": 1.0}},
    "training": {"wall_s": 90.0, "seeds": [0], "freeze_trained": True,
                 "relays": {"R5": {"episodes_to_converge": 100, "final_failure_rate": 0.0}}},
    "export": {"relays": {"R5": {"c_equals_reference": True, "c_equals_ort": True,
                                 "int8_float_action_agreement": 0.999}}},
    "settings": {"threshold": {"pickup_a": {"R5": 3.1}, "delay_steps": {"R5": 0}},
                 "inverse_time": {"pickup_a": {"R5": 2.0}, "time_dial": {"R5": 0.5}},
                 "rl": {"supervision_mult": 1.15, "reset_interlock_mult": 1.5, "reset_interlock_rel": 0.9,
                        "supervision_a": {"R5": 2.4}}},
    "plots": ["robustness.png"],
}


def test_markdown_has_every_section():
    md = markdown(REPORT)
    for heading in ("Failure rates", "Response time", "Robustness", "Security", "Training", "Export",
                    "Baseline settings", "Plots"):
        assert f"## {heading}" in md
    assert "1.00% [0.10%, 5.00%]" in md   # our rate and its interval, and the paper's two rows
    assert "| Paper: RL (published) | - | - | - | 0.26% | 0.00% | 0.08% | 0.00% |" in md
    assert "| RL (float) | `quick.toml` (abababab) | 0 | 100 | 1.00% [0.10%, 5.00%] |" in md
    assert ("Level floor: in 0.32% [0.10%, 5.00%] of the local fault episodes and 0.70% [0.10%, 5.00%] "
            "of the backup") in md
    assert "below 1.15 times its normal-operation peak" in md
    assert "- RL (float), primary: R1 4.2 (7.3), R5 5.2 (7.3), R4 no trip" in md and "RL (float), backup:" not in md
    assert "Failures at +15% by relay and kind:" in md and "- RL (float): R1 FP_NO_FAULT 1" in md
    assert "- Threshold: none" in md
    assert "RL overcurrent supervision (1.15 times the normal-operation peak;" in md and "R5 2.4 A" in md
    graded = {**REPORT["settings"]["rl"], "supervision_mult_relay": {"R3": 1.25}}
    assert ("RL overcurrent supervision (1.15 times the normal-operation peak, R3 1.25 times; below it"
            in markdown({**REPORT, "settings": {**REPORT["settings"], "rl": graded}}))
    assert "at or above 1.5 times that peak a reset is honoured only once the current has fallen below 0.9" in md
    assert "Reset interlock: at or above" in md and "risen" not in md
    rise = {**REPORT["settings"]["rl"], "reset_interlock_rise": 1.4, "reset_interlock_memory_cycles": 4.0}
    md = markdown({**REPORT, "settings": {**REPORT["settings"], "rl": rise}})
    assert ("Reset interlock: once the current has risen to 1.4 times its average over 4.0 cycles (a step, not "
            "a load's drift), at or above 1.5 times that peak a reset is honoured only once") in md
    assert "pu, or rising" not in md
    volt = {**rise, "reset_interlock_v_hold_pu": 0.9, "reset_interlock_v_rise_pu": 0.02}
    md = markdown({**REPORT, "settings": {**REPORT["settings"], "rl": volt}})
    assert ("three samples back under a voltage at or above 0.9 pu, or rising by more than 0.02 pu (a clearing, "
            "not the fault's DC swing).") in md
    assert "Step backstop" not in md
    bs = {**volt, "backstop_rise": 1.3, "backstop_drop": 1.15, "backstop_memory_cycles": 4.0,
          "backstop_a": {"R2": 12.5, "R3": 30.1}, "backstop_delay_cycles": {"R2": 12.0, "R3": 16.0}}
    md = markdown({**REPORT, "settings": {**REPORT["settings"], "rl": bs}})
    assert ("Step backstop (a definite-time trip of the relay's own, beside the learned policy): where the current "
            "has risen to 1.3 times its average over 4.0 cycles and stays above 1.15 times it: R2 at or above "
            "12.5 A after 12.0 cycles, R3 at or above 30.1 A after 16.0 cycles.") in md
    assert "Decline reset" not in md
    md = markdown({**REPORT, "settings": {**REPORT["settings"], "rl": {**bs, "decline_reset_rel": {"R2": 0.85}}}})
    assert ("Decline reset: a counting relay resets where its largest phase current has fallen below this ratio "
            "times its value three samples back: R2 0.85.") in md


def test_markdown_counts_backstop_trips():
    """The failure-rate section names, per class, the episodes a step backstop tripped in; none: no line."""
    assert "step backstop's" not in markdown(REPORT)
    fr = {c: {"rl": {**ROW, "backstop_trips": n}, "threshold": {**ROW, "backstop_trips": 0}}
          for c, n in (("local_fault", 3), ("backup", 0), ("remote_fault", 1), ("no_fault", 0))}
    md = markdown({**REPORT, "failure_rates": fr})
    assert ("Episodes in which a relay's trip was its step backstop's (not its learned policy's): local fault "
            "RL (float) 3; remote fault RL (float) 1.") in md


def test_markdown_lists_the_learned_relays_failed_episodes():
    """The failure-rate section lists the RL relays' failed episodes line by line; where the int8
    firmware failed the same episodes with the same trips it says so in one line; none listed: no list."""
    assert "failed episodes" not in markdown(REPORT)
    none = {c: {m: {**ROW, "listed": []} for m in ("rl", "rl_int8")} for c in ("local_fault", "backup")}
    assert "failed episodes" not in markdown({**REPORT, "failure_rates": none})
    row = {"episode": 1047, "failures": {"R3": "FP_NO_FAULT"}, "fault_at": "line L24 at 0.31", "fault_type": "BG",
           "rf_ohm": 318.4, "fault_step": 60, "trip_step": [-1, 95, 99, -1, -1], "relay": "R4"}
    fr = {c: {m: {**ROW, "listed": [row] if c == "backup" else []} for m in ("rl", "rl_int8", "threshold")}
          for c in ("local_fault", "backup", "remote_fault", "no_fault")}
    md = markdown({**REPORT, "failure_rates": fr})
    assert ("- backup episode 1047 (due: R4): {'R3': 'FP_NO_FAULT'}, BG at line L24 at 0.31, rf 318.4 ohm, "
            "fault at 60, trips [-1, 95, 99, -1, -1]") in md
    assert "RL (int8 firmware): the same failed episodes, with the same trips." in md
    assert f"--episodes {ROW['n']} --trace E" in md
    fr["backup"]["rl_int8"]["listed"] = [{**row, "trip_step": [-1, 95, -1, -1, -1]}]
    md = markdown({**REPORT, "failure_rates": fr})
    assert md.count("- backup episode 1047") == 2 and "the same failed episodes" not in md
