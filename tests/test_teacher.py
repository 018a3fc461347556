"""The teacher, a hand-written graded counter policy (trainer/teacher.py): the yardstick coordinates the easy
cases and refuses bad settings."""

import numpy as np
import pytest

from emulator.plant.scenarios import EvalClass
from trainer.evaluate import CallableBank
from trainer.failures import Failure, classify
from trainer.sim import FeederSim
from trainer.teacher import ResetRule, teacher_policies, teacher_policy


def _run(plant, scen, bank, steps=120):
    sim = FeederSim(plant, steps, np.random.default_rng(0))
    sim.reset(scen)
    bank.reset(len(scen))
    for _ in range(steps):
        acts, _ = bank.decide(sim)
        sim.step(acts)
    return sim


def test_tree_heights(quick_plant):   # the heights the teacher's counters are chosen by
    assert {r: quick_plant.section.relays[r].height for r in quick_plant.section.names} == \
        {"R1": 0, "R2": 2, "R3": 3, "R4": 1, "R5": 0}


def test_teacher_policy_clears_a_bolted_leaf_fault_alone(quick_plant):
    bank = CallableBank(quick_plant, teacher_policies(quick_plant))
    scen = quick_plant.sampler.sample(np.random.default_rng(11), 24, cls=EvalClass.LOCAL_FAULT, relay="R5")
    scen.faults.rf_ohm[:] = 0.5
    sim = _run(quick_plant, scen, bank)
    r5 = quick_plant.section.names.index("R5")
    assert np.all(sim.cleared_by == r5)
    # armed within 2 samples of inception, tripped one counter unit (tick samples) later
    assert np.all(sim.trip_step[:, r5] - scen.fault_step <= 2 + quick_plant.agent.tick)
    assert np.all(classify(sim.record()) == Failure.OK)


def test_teacher_policy_holds_in_normal_operation(quick_plant):
    bank = CallableBank(quick_plant, teacher_policies(quick_plant))
    scen = quick_plant.sampler.sample(np.random.default_rng(12), 32, cls=EvalClass.NO_FAULT)
    sim = _run(quick_plant, scen, bank)
    assert np.all(sim.trip_step < 0)


def test_teacher_settings_are_checked(quick_plant):
    with pytest.raises(ValueError, match="counters"):
        teacher_policies(quick_plant, counters=(0, 5))
    with pytest.raises(ValueError, match="stop_samples"):
        teacher_policy(0, 1.0, (1,), ResetRule.FLAT, stop_samples=4)
    with pytest.raises(ValueError, match="rel"):
        teacher_policy(0, 1.0, (1,), ResetRule.DECLINE, rel=1.5)


def _obs(i_pu, counter):
    """Observations (B, 26) from phase-a current histories (B, 4) (oldest first); b, c at 1 pu."""
    i_pu = np.asarray(i_pu, dtype=np.float32)
    obs = np.zeros((len(i_pu), 26), dtype=np.float32)
    for j in range(4):
        obs[:, 6 * j] = i_pu[:, j]
        obs[:, 6 * j + 1: 6 * j + 3] = 1.0
        obs[:, 6 * j + 3: 6 * j + 6] = 1.0
    obs[:, 24] = 1.0
    obs[:, 25] = counter
    return obs


@pytest.mark.parametrize("rule", list(ResetRule))
def test_teacher_rules(rule):
    act = teacher_policy(2, 0.1, (1, 5, 7, 9), rule)
    # idle, current rising: arm with the height's counter
    assert act(_obs([[1, 1, 1, 3]], 0)).tolist() == [7]
    # armed, rising: count down
    assert act(_obs([[3, 5, 7, 9]], 4)).tolist() == [0]
    # armed, a flat stretch of two samples (a DFT pause or a clearing in the first cycle)
    flat = act(_obs([[5, 7, 7, 7]], 4)).tolist()
    assert flat == ([10] if rule is ResetRule.FLAT else [0])
    # armed, falling well below its value three samples back (the fault left the DFT window)
    assert act(_obs([[9, 8, 6, 4]], 4)).tolist() == [10]
    # armed, a small dip (the DFT's, well within rel): the decline rule keeps counting
    assert act(_obs([[9, 9.2, 9.0, 8.9]], 4)).tolist() == ([10] if rule is ResetRule.FLAT else [0])


def test_teacher_pickup_gates_arming_and_drops_out():
    act = teacher_policy(2, 0.1, (1, 5, 7, 9), ResetRule.DECLINE, pickup_pu=2.0)
    assert act(_obs([[1, 1, 1, 1.8]], 0)).tolist() == [0]      # a rise below the pickup: no arming
    assert act(_obs([[1, 1, 1, 3]], 0)).tolist() == [7]        # above it: arm
    assert act(_obs([[3, 5, 7, 9]], 4)).tolist() == [0]        # armed, above: count down
    assert act(_obs([[1.2, 1.3, 1.2, 1.3]], 4)).tolist() == [10]   # armed below the pickup: drop out
    assert act(_obs([[1.2, 1.3, 1.2, 1.3]], 0)).tolist() == [0]    # idle below it: hold
    # with a drop-out ratio of 0.9 an armed relay keeps counting down to 1.8 pu and resets below it
    hyst = teacher_policy(2, 0.1, (1, 5, 7, 9), ResetRule.DECLINE, pickup_pu=2.0, dropout=0.9)
    assert act(_obs([[1.9, 1.95, 1.9, 1.95]], 4)).tolist() == [10]
    assert hyst(_obs([[1.9, 1.95, 1.9, 1.95]], 4)).tolist() == [0]
    assert hyst(_obs([[1.7, 1.75, 1.7, 1.75]], 4)).tolist() == [10]
    assert hyst(_obs([[1, 1, 1, 1.95]], 0)).tolist() == [0]     # arming still needs the pickup


def test_teacher_pickup_sits_above_normal_operation(quick_plant):
    from trainer.setup import normal_currents_pu, normal_peak_pu
    from trainer.teacher import teacher_settings

    peak = normal_peak_pu(normal_currents_pu(quick_plant), quick_plant.samples_per_cycle)
    assert peak.shape == (5,) and (peak > 0.1).all() and (peak < 10).all()   # load currents, in pu
    assert teacher_settings(quick_plant, ResetRule.DECLINE)[1]["pickup_mult"] == 1.5
    assert teacher_settings(quick_plant, ResetRule.FLAT)[1]["pickup_mult"] == 0.0
    with pytest.raises(ValueError, match="unknown teacher setting 'pickup'"):
        teacher_settings(quick_plant, pickup=1.0)
    with pytest.raises(ValueError, match="pickup_mult"):
        teacher_policies(quick_plant, pickup_mult=-1.0)
    with pytest.raises(ValueError, match="pickup_mult_relay names 'R9'"):
        teacher_policies(quick_plant, pickup_mult_relay={"R9": 1.1})
    with pytest.raises(ValueError, match="pickup_mult"):
        teacher_policies(quick_plant, pickup_mult_relay={"R2": -1.0})


def test_teacher_pickup_per_relay(quick_plant):
    """``pickup_mult_relay`` moves the named relays' pickups only: a current between the two pickups
    arms R2 at 1.1 x its peak and not at 1.5 x; R1 is untouched."""
    from trainer.setup import normal_currents_pu, normal_peak_pu

    names = quick_plant.section.names
    peak = dict(zip(names, normal_peak_pu(normal_currents_pu(quick_plant), quick_plant.samples_per_cycle), strict=True))
    base = teacher_policies(quick_plant, ResetRule.DECLINE, pickup_mult=1.5)
    per = teacher_policies(quick_plant, ResetRule.DECLINE, pickup_mult=1.5, pickup_mult_relay={"R2": 1.1})
    for r, armed in (("R2", True), ("R1", False)):
        i_pu = 1.3 * float(peak[r])
        obs = _obs([[0.4 * i_pu, 0.6 * i_pu, 0.8 * i_pu, i_pu]], 0)        # a rise to 1.3 x the peak
        assert base[r](obs).tolist() == [0]
        assert (per[r](obs)[0] > 0) == armed


def test_teacher_decline_holds_under_a_depressed_voltage():
    """A falling current under a low, flat voltage is the DFT's swing on the DC offset: keep counting;
    the same fall with the voltage recovering (or never depressed) is a clearing: reset."""
    act = teacher_policy(2, 0.1, (1, 5, 7, 9), ResetRule.DECLINE, v_hold_pu=0.9)
    swing = _obs([[36, 35.5, 33, 30]], 4)
    swing[:, 3:24:6] = 0.3                                         # phase-a voltage held at 0.3 pu
    assert act(swing).tolist() == [0]
    recovering = swing.copy()
    recovering[:, 21] = 0.45                                       # the latest sample recovers by 0.15 pu
    assert act(recovering).tolist() == [10]
    assert act(_obs([[36, 35.5, 33, 30]], 4)).tolist() == [10]     # voltage at 1 pu: a clearing
    assert teacher_policy(2, 0.1, (1, 5, 7, 9), ResetRule.DECLINE)(swing).tolist() == [10]   # hold off


def test_teacher_window_arming_catches_a_slow_rise():
    """Rising 0.07 pu per sample (below delta 0.1) through a 2 pu pickup: only Arm.WINDOW arms; a
    steady current above the pickup (load growth) arms neither."""
    from trainer.teacher import Arm

    slow = _obs([[1.95, 2.02, 2.09, 2.16]], 0)
    flat = _obs([[2.5, 2.5, 2.5, 2.5]], 0)
    step = teacher_policy(2, 0.1, (1, 5, 7, 9), ResetRule.DECLINE, pickup_pu=2.0, arm=Arm.STEP)
    window = teacher_policy(2, 0.1, (1, 5, 7, 9), ResetRule.DECLINE, pickup_pu=2.0, arm=Arm.WINDOW)
    assert step(slow).tolist() == [0] and window(slow).tolist() == [7]
    assert step(flat).tolist() == [0] and window(flat).tolist() == [0]
    for height, want in ((0, [0]), (1, [5]), (2, [7])):     # window_upstream: a leaf arms on a step only
        upstream = teacher_policy(height, 0.1, (1, 5, 7, 9), ResetRule.DECLINE, pickup_pu=2.0,
                                 arm=Arm.WINDOW_UPSTREAM)
        assert upstream(slow).tolist() == want
    with pytest.raises(ValueError, match="arm"):
        teacher_policy(2, 0.1, (1, 5, 7, 9), ResetRule.DECLINE, arm="window")


def test_teacher_level_arming_follows_the_pickup_alone():
    """Arm.LEVEL arms an idle relay whenever its current is above the pickup, rising or not (a steady
    fault current after a spurious reset re-arms it); at or below the pickup it holds; armed, it
    counts down while the current stays up. It needs a pickup."""
    from trainer.teacher import Arm

    level = teacher_policy(2, 0.1, (1, 5, 7, 9), ResetRule.DECLINE, pickup_pu=2.0, arm=Arm.LEVEL)
    assert level(_obs([[2.5, 2.5, 2.5, 2.5]], 0)).tolist() == [7]      # steady above the pickup
    assert level(_obs([[2.6, 2.55, 2.5, 2.45]], 0)).tolist() == [7]    # slowly falling, still above it
    assert level(_obs([[1.9, 1.95, 2.0, 2.0]], 0)).tolist() == [0]     # at the pickup: no
    assert level(_obs([[2.5, 2.5, 2.5, 2.5]], 5)).tolist() == [0]      # armed: count down
    with pytest.raises(ValueError, match="needs a pickup"):
        teacher_policy(2, 0.1, (1, 5, 7, 9), ResetRule.DECLINE, arm=Arm.LEVEL)
    for height, want in ((0, [0]), (1, [5]), (2, [7])):     # level_upstream: a leaf arms on a rise only
        upstream = teacher_policy(height, 0.1, (1, 5, 7, 9), ResetRule.DECLINE, pickup_pu=2.0,
                                 arm=Arm.LEVEL_UPSTREAM)
        assert upstream(_obs([[2.5, 2.5, 2.5, 2.5]], 0)).tolist() == want
        assert upstream(_obs([[1.95, 2.02, 2.09, 2.16]], 0)).tolist() == [[1, 5, 7][height]]   # a slow rise


def test_teacher_command_reports_each_class_by_relay_and_kind(capsys, quick_plant):
    """``nestrelay teacher``: the teacher alone on the four classes, failures named by relay."""
    import json
    from pathlib import Path

    from nestrelay.cli import main

    quick = Path(__file__).resolve().parents[1] / "configs" / "quick.toml"
    assert main(["teacher", "--config", str(quick), "--episodes", "20", "--counters", "1,5,7,9"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["counters"] == [1, 5, 7, 9] and set(out["classes"]) == {"local_fault", "backup", "remote_fault",
                                                                        "no_fault"}
    for row in out["classes"].values():
        assert 0.0 <= row["failure_rate"] <= 1.0
        for key, n in row["kinds"].items():
            relay, kind = key.split()
            assert relay in quick_plant.section.names and Failure[kind] != Failure.OK and n >= 1
