"""The evaluation harness on the quick plant: baselines set from the plant's own studies, run
through the same episodes, breakers and failure rules as the RL relays."""

import numpy as np
import pytest

from emulator.plant.scenarios import EvalClass
from trainer import evaluate as ev
from trainer.baselines import BaselineConfig, curve_time_s
from trainer.failures import Failure


@pytest.fixture(scope="module")
def settings(quick_plant):
    bcfg = BaselineConfig()
    study = ev.current_study(quick_plant, 60, seed=5)
    return bcfg, study, ev.threshold_settings(quick_plant, study, bcfg), ev.inverse_time_settings(quick_plant, bcfg)


def test_threshold_pickups_sit_between_load_and_fault(quick_plant, settings):
    _, study, (pick, delay), _ = settings
    for r, name in enumerate(quick_plant.section.names):
        assert np.median(study[name]["pre_a"]) < pick[r] < np.median(study[name]["post_a"])
        assert delay[r] == quick_plant.section.relays[name].height * 3 * quick_plant.samples_per_cycle


def test_inverse_time_is_coordinated_on_the_zone_fault_studies(quick_plant, settings):
    bcfg, _, _, (pick, td) = settings
    names = quick_plant.section.names
    R = len(names)
    for child in names:
        parent = quick_plant.section.relays[child].parent
        if parent is None:
            continue
        c, p = names.index(child), names.index(parent)
        fb, lm, trend = ev.zone_fault_study(quick_plant, child)
        i = np.abs(quick_plant.solver.solve(lm, trend, fb, np.zeros((len(fb), R), bool)).i_a).max(axis=2)
        t_c = curve_time_s(i[:, c] / pick[c], td[c], bcfg)
        t_p = curve_time_s(i[:, p] / pick[p], td[p], bcfg)
        both = np.isfinite(t_c) & np.isfinite(t_p)
        assert both.sum() > 50 and np.all(t_p[both] - t_c[both] >= bcfg.cti_s - 1e-9)


def test_inverse_time_is_coordinated_on_sampled_plant_faults(quick_plant, settings):
    bcfg, _, _, (pick, td) = settings
    names = quick_plant.section.names
    rng = np.random.default_rng(9)
    R = len(names)
    for child in names:
        parent = quick_plant.section.relays[child].parent
        if parent is None:
            continue
        c, p = names.index(child), names.index(parent)
        scen = quick_plant.sampler.sample(rng, 40, cls=EvalClass.LOCAL_FAULT, relay=child)
        ph = quick_plant.solver.solve(scen.load_mult, scen.trend, scen.faults, np.zeros((40, R), bool))
        i = np.abs(ph.i_a).max(axis=2)
        t_c = curve_time_s(i[:, c] / pick[c], td[c], bcfg)
        t_p = curve_time_s(i[:, p] / pick[p], td[p], bcfg)
        both = np.isfinite(t_c) & np.isfinite(t_p)
        # backup slower than its primary by at least the interval, on faults outside the study set too
        assert np.all(t_p[both] - t_c[both] >= bcfg.cti_s - 1e-9)


def test_baselines_run_through_the_same_episodes(quick_plant, settings):
    bcfg, _, (th_pick, th_delay), (it_pick, it_td) = settings
    banks = {"threshold": ev.ThresholdBank(quick_plant, th_pick, th_delay),
             "inverse_time": ev.InverseTimeRelays(quick_plant, it_pick, it_td, bcfg)}
    cfg = ev.EvalConfig(episodes_per_class=20, horizon_cycles=90, batch=20)
    kept = {}
    rates = ev.failure_rates(quick_plant, banks, cfg, seed=11, progress=False, keep=kept)
    assert set(rates) == {"local_fault", "backup", "remote_fault", "no_fault"}
    for row in rates.values():
        for entry in row.values():
            assert entry["ci"][0] <= entry["rate"] <= entry["ci"][1] and entry["n"] == 20
    # the same episodes for both methods
    assert np.array_equal(kept[("local_fault", "threshold")][0].faults.rf_ohm,
                          kept[("local_fault", "inverse_time")][0].faults.rf_ohm)
    stats, _ = ev.response_times(quick_plant, kept, list(banks))
    assert stats["inverse_time"]["primary"]["median"] >= 100.0     # inverse time is 0.1 s or more
    assert stats["threshold"]["primary"]["median"] < stats["inverse_time"]["primary"]["median"]
    # per relay: the relay due to trip (the zone's owner, or the backup); the counts add up to the role's
    for method in banks:
        for role, cname in (("primary", "local_fault"), ("backup", "backup")):
            who = kept[(cname, method)][1]
            per = stats[method][role]["per_relay"]
            assert set(per) == {quick_plant.section.names[r] for r in np.unique(who)}
            assert sum(d["n"] for d in per.values()) == stats[method][role]["n"]


def test_rl_bank_null_policy_fails_every_local_fault(quick_plant):
    """A relay that never trips is a false negative in every local-fault episode (no vacuous pass)."""
    scen, who = ev.class_scenarios(quick_plant, EvalClass.LOCAL_FAULT, 10, seed=3)
    res = ev.run_episodes(quick_plant, ev.RLBank(quick_plant, {}), scen, 200, 16, 3)
    assert np.all(res.kinds[np.arange(10), who] == Failure.FN_PRIMARY)


def test_level_floor_counts_the_faults_below_a_robust_pickup(quick_plant):
    """Bolted faults all sit above the level floor; far-out high-impedance faults at light load all sit
    below it; the share grows with the load margin and is the relays' shares pooled."""
    from trainer.setup import normal_currents_pu, normal_peak_pu

    peak = normal_peak_pu(normal_currents_pu(quick_plant, episodes=40), quick_plant.samples_per_cycle)
    kept = {}
    for cname, cls in (("local_fault", EvalClass.LOCAL_FAULT), ("backup", EvalClass.BACKUP)):
        scen, who = ev.class_scenarios(quick_plant, cls, 40, seed=9, trend_range=(0.7, 0.7))
        kept[(cname, "rl")] = (scen, who, None)

    def with_rf(rf_ohm):
        for scen, _, _ in kept.values():
            scen.faults.rf_ohm[:] = rf_ohm

    with_rf(0.01)
    bolted = ev.level_floor(quick_plant, kept, 0.15, peak)
    assert bolted["over_pct"] == 15.0 and bolted["local_fault"]["rate"] == 0 and bolted["backup"]["rate"] == 0
    with_rf(1e5)
    far = ev.level_floor(quick_plant, kept, 0.15, peak)
    assert far["local_fault"]["rate"] == 1 and far["backup"]["rate"] == 1
    with_rf(np.geomspace(1.0, 3000.0, 40))                    # both classes hold 40 episodes
    low, high = (ev.level_floor(quick_plant, kept, over, peak) for over in (0.0, 0.3))
    for cname in ("local_fault", "backup"):
        assert low[cname]["rate"] <= high[cname]["rate"]
        who = kept[(cname, "rl")][1]
        pooled = sum(v * (who == quick_plant.section.names.index(r)).sum() for r, v in high[cname]["per_relay"].items())
        assert pooled / len(who) == pytest.approx(high[cname]["rate"])


def test_robustness_names_which_relay_failed_how(quick_plant):
    """A bank that never trips fails every local fault of R5 as R5's missed primary, at every point."""
    cfg = ev.EvalConfig(episodes_per_class=150, horizon_cycles=30, batch=30, robustness_pct=(0, 15))
    rob = ev.robustness(quick_plant, {"rl": ev.RLBank(quick_plant, {})}, cfg, seed=4, progress=False)
    for sweep in ("peak_load", "mean_load"):
        d = rob[sweep]
        assert d["n"] == 30 and len(d["kinds"]["rl"]) == 2
        for rate, kinds in zip(d["rl"], d["kinds"]["rl"], strict=True):
            assert kinds["R5 FN_PRIMARY"] == 10                  # the 10 local faults of 30 episodes
            assert rate >= round(10 / 30, 6)                        # rates carry six decimals
            assert all(k.split()[0] in quick_plant.section.names for k in kinds)
    assert ev.kind_counts(np.array([[0, Failure.FN_PRIMARY], [Failure.FP_NO_FAULT, Failure.FN_PRIMARY]]),
                          ["A", "B"]) == {"A FP_NO_FAULT": 1, "B FN_PRIMARY": 2}


def test_evaluation_on_ray_is_the_serial_evaluation(tmp_path, random_export):
    """`nestrelay evaluate --workers 2`: Table V, response times, robustness and security from Ray
    tasks (a local cluster, one task per lockstep batch and per method's security hours, every worker
    building its own plant and banks, the int8 firmware among them) equal the serial run's."""
    from nestrelay.config import load_config
    from nestrelay.pipeline import int8_policies_for, run_evaluation

    cfg = load_config().with_overrides(evaluation={"robustness_pct": [0, 15], "security_hours": 0.001,
                                                   "security_segment_s": 1.0, "pdf_episodes": 20, "batch": 5})
    keys = ("failure_rates", "response_time_ms", "robustness", "security", "level_floor", "settings")
    int8 = int8_policies_for(random_export)
    serial = run_evaluation(cfg, random_export, tmp_path / "serial", episodes=12, progress=False, int8_policies=int8)
    on_ray = run_evaluation(cfg, random_export, tmp_path / "ray", episodes=12, progress=False, int8_policies=int8,
                            workers=2)
    assert {k: on_ray[k] for k in keys} == {k: serial[k] for k in keys}
    assert set(serial["failure_rates"]["local_fault"]) == {"rl", "rl_int8", "threshold", "inverse_time"}
    assert serial["security"]["rl_int8"]["segments"] == 4
