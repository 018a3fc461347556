"""The batched simulator: event-driven network states, clearing, DC offset and the episode record."""

import numpy as np
import pytest

from emulator.plant.scenarios import EvalClass
from trainer.failures import Failure, classify
from trainer.sim import FeederSim


def _run(plant, scen, trip_at: dict, steps: int):
    sim = FeederSim(plant, steps, np.random.default_rng(0))
    sim.reset(scen)
    names = plant.section.names
    mags = []
    for n in range(steps):
        trips = np.zeros((len(scen), len(names)), bool)
        for relay, step in trip_at.items():
            trips[:, names.index(relay)] = n == step
        sim.step(None, trips)
        mags.append(sim.mag.copy())
    return sim, np.array(mags)


def test_downstream_clearing_returns_upstream_currents_to_load(quick_plant):
    scen = quick_plant.sampler.sample(np.random.default_rng(4), 8, cls=EvalClass.LOCAL_FAULT, relay="R5")
    scen.faults.rf_ohm[:] = 0.0
    scen.fault_step[:] = 20
    _, uncleared = _run(quick_plant, scen, {}, 60)
    sim, mags = _run(quick_plant, scen, {"R5": 22}, 120)
    r4 = quick_plant.section.names.index("R4")
    assert np.all(sim.cleared_step == 22) and np.all(sim.cleared_by == quick_plant.section.names.index("R5"))
    assert uncleared[50, :, r4, :3].max(axis=1).min() > 20.0     # R4 sees the fault while it persists
    # two cycles after the breaker opened, R4 carries load again: no decaying DC leaking into the DFT
    assert mags[22 + 2 * 16 + 1:, :, r4, :3].max() < 2.0
    kinds = classify(sim.record())
    assert np.all(kinds == Failure.OK)


def test_breaker_failure_leaves_the_fault_for_the_backup(quick_plant):
    scen = quick_plant.sampler.sample(np.random.default_rng(5), 6, cls=EvalClass.BACKUP, relay="R4")
    scen.fault_step[:] = 20
    sim, _ = _run(quick_plant, scen, {"R5": 22, "R4": 40}, 80)
    names = quick_plant.section.names
    rec = sim.record()
    assert np.all(sim.cleared_by == names.index("R4")) and np.all(sim.cleared_step == 40)
    assert np.all(rec.primary_fail_step[:, names.index("R4")] == 22)
    assert np.all(classify(rec) == Failure.OK)


def test_silent_primary_fails_at_the_deadline(quick_plant):
    """A primary that never trips has failed ``primary_deadline_cycles`` after inception: from then
    on its backup is rewarded as a backup (trip +100, hold -2) and must trip; the primary's miss
    counts even though the backup cleared the fault."""
    scen = quick_plant.sampler.sample(np.random.default_rng(6), 4, cls=EvalClass.BACKUP, relay="R4")
    scen.breaker_fail[:] = False
    scen.fault_step[:] = 20
    names = quick_plant.section.names
    r4, r5 = names.index("R4"), names.index("R5")
    deadline = 20 + quick_plant.agent.deadline_steps(quick_plant.samples_per_cycle)
    sim = FeederSim(quick_plant, deadline + 10, np.random.default_rng(0))
    sim.reset(scen)
    rewards = []
    for n in range(deadline + 10):
        trips = np.zeros((4, len(names)), bool)
        trips[:, r4] = n == deadline + 3
        rewards.append(sim.step(None, trips).reward[:, r4])
    rewards = np.array(rewards)
    rw = quick_plant.reward
    assert np.all(rewards[deadline - 1] == rw.outside_hold)      # primary not yet failed
    assert np.all(rewards[deadline] == rw.backup_hold)           # failed from the deadline on
    assert np.all(rewards[deadline + 3] == rw.backup_trip)
    rec = sim.record()
    assert np.all(rec.primary_fail_step[:, r4] == deadline)
    kinds = classify(rec)
    assert np.all(kinds[:, r5] == Failure.FN_PRIMARY) and np.all(kinds[:, r4] == Failure.OK)


def test_learning_window_follows_the_last_event(quick_plant):
    """The window closes ``tail`` steps after the episode's last event: the primary deadline while the
    fault is present, then the breaker opening that clears it; 0 keeps every step."""
    scen = quick_plant.sampler.sample(np.random.default_rng(8), 2, cls=EvalClass.LOCAL_FAULT, relay="R5")
    scen.breaker_fail[:] = False
    scen.fault_step[:] = 20
    deadline = quick_plant.agent.deadline_steps(quick_plant.samples_per_cycle)
    r5 = quick_plant.section.names.index("R5")
    sim = FeederSim(quick_plant, 200, np.random.default_rng(0))
    sim.reset(scen)
    tail = 10
    inside = []
    for n in range(200):
        inside.append(sim.learning_window(tail).copy())
        assert sim.learning_window(0).all()
        trips = np.zeros((2, len(quick_plant.section.names)), bool)
        trips[1, r5] = n == 60            # episode 1: cleared after the deadline, at step 60
        sim.step(None, trips)
    inside = np.array(inside)
    last = [20 + deadline + tail, max(20 + deadline, 60 + quick_plant.agent.op_steps(16)) + tail]
    for e in range(2):
        assert inside[: last[e] + 1, e].all() and not inside[last[e] + 1:, e].any()


def _always_arm(sim: FeederSim, scen, steps: int) -> FeederSim:
    """Every relay: 'set 1' while its counter is idle, countdown otherwise (trips ``tick`` steps in)."""
    obs = sim.reset(scen)
    for _ in range(steps):
        obs = sim.step(np.where(obs[:, :, -1] == 0, 1, 0)).obs
    return sim


def test_supervision_holds_relays_below_their_level(quick_plant):
    """docs/relay_agent.md section 4a: below ``sup_pu`` (supervision_mult times the normal-operation
    peak, supervision_mult_relay's multiple at the relays it names) every action is reset, so a relay
    that arms at every step never trips in normal operation; a bolted fault lifts the hold; ``sup_pu =
    0`` is off. The caller's actions are not changed."""
    from dataclasses import replace

    from trainer.relay_rules import supervise
    from trainer.setup import normal_currents_pu, normal_peak_pu, rules_calibration, without_rules

    cal = quick_plant.calibration
    peak = normal_peak_pu(normal_currents_pu(quick_plant), quick_plant.samples_per_cycle)
    np.testing.assert_array_equal(cal.i_peak_pu, peak)
    assert quick_plant.agent.supervision_mult == 1.15 and cal.sup_pu.dtype == np.float32
    names = quick_plant.section.names
    assert quick_plant.agent.supervision_mult_relay == {"R3": 1.25}     # the presets: R3 graded above R2
    mult = np.array([1.25 if r == "R3" else 1.15 for r in names])
    np.testing.assert_array_equal(cal.sup_pu, (mult * peak).astype(np.float32))
    flat = rules_calibration(replace(quick_plant, agent=replace(quick_plant.agent, supervision_mult_relay={})))
    np.testing.assert_array_equal(flat.sup_pu, (np.full(len(names), 1.15) * peak).astype(np.float32))  # float64 product
    with pytest.raises(ValueError, match="supervision_mult_relay names 'R9'"):
        rules_calibration(replace(quick_plant, agent=replace(quick_plant.agent,
                                                                   supervision_mult_relay={"R9": 1.2})))
    normal = quick_plant.sampler.sample(np.random.default_rng(7), 16, cls=EvalClass.NO_FAULT)
    held = _always_arm(FeederSim(quick_plant, 40, np.random.default_rng(0)), normal, 40)
    assert np.all(held.trip_step < 0)
    off = without_rules(quick_plant)
    free = _always_arm(FeederSim(off, 40, np.random.default_rng(0)), normal, 40)
    tick = quick_plant.agent.tick
    assert np.all(free.trip_step == tick)
    fault = quick_plant.sampler.sample(np.random.default_rng(8), 8, cls=EvalClass.LOCAL_FAULT, relay="R5")
    fault.faults.rf_ohm[:] = 0.0
    fault.fault_step[:] = 20
    sim = _always_arm(FeederSim(quick_plant, 40, np.random.default_rng(0)), fault, 40)
    r5 = quick_plant.section.names.index("R5")
    assert np.all((sim.trip_step[:, r5] > 20) & (sim.trip_step[:, r5] <= 22 + tick))
    acts = np.ones((2, 5), dtype=np.int64)
    mag = np.zeros((2, 5, 6), np.float32)
    mag[0, :, 1] = cal.sup_pu            # at the level: not held (strictly below holds)
    np.testing.assert_array_equal(supervise(acts, mag, cal.sup_pu[None]), [[1] * 5, [10] * 5])
    assert np.all(acts == 1)


def _arm_then_reset(sim: FeederSim, scen, steps: int) -> FeederSim:
    """Every relay: 'set 3' while its counter is idle, reset once it is armed (it never trips unless
    its resets are refused)."""
    obs = sim.reset(scen)
    for _ in range(steps):
        obs = sim.step(np.where(obs[:, :, -1] == 0, 3, 10)).obs
    return sim


def test_reset_interlock_refuses_resets_at_or_above_its_level(quick_plant):
    """docs/relay_agent.md section 4a: at or above ``il_pu`` (reset_interlock_mult times the
    normal-operation peak) a reset is a countdown unless the current has fallen below
    ``reset_interlock_rel`` times its value three samples back; below ``sup_pu`` the supervision's
    reset comes first, and ``il_pu = 0`` is off. So a relay that arms and then resets in a bolted fault
    trips (the preset's interlock, its rise seen at inception); without the interlock it never does,
    and in normal operation the supervision holds it reset either way."""
    import dataclasses

    from trainer.relay_rules import ResetInterlock, supervise
    from trainer.setup import without_rules

    cal = quick_plant.calibration
    assert quick_plant.agent.reset_interlock_rel == 0.9 and quick_plant.agent.reset_interlock_rise == 1.4
    np.testing.assert_array_equal(cal.il_pu, (1.15 * cal.i_peak_pu).astype(np.float32))   # the preset's
    sup, il = cal.sup_pu[None], (1.25 * cal.i_peak_pu).astype(np.float32)                 # a level above it
    acts = np.full((1, 5), 10)
    mag, old = np.zeros((5, 6), np.float32), np.zeros((5, 6), np.float32)
    # at, above, above the interlock's level; between the supervision's (1.15) and it (1.25); below both
    mag[:, 2] = il * np.float32([1.0, 2.0, 2.0, 0.96, 0.5])
    old[:, 0] = mag[:, 2] / np.float32([1.0, 0.95, 0.85, 1.0, 1.0])  # steady, falling by 5%, by 15%

    def held(rel, level=il):
        lock = ResetInterlock(5, level, rel)
        lock.prefill(mag)
        return lock.step(mag, old)[None]

    np.testing.assert_array_equal(supervise(acts, mag[None], sup, 10, held(0.9)), [[0, 0, 10, 10, 10]])
    np.testing.assert_array_equal(supervise(acts, mag[None], sup, 10, held(0.8)), [[0, 0, 0, 10, 10]])
    np.testing.assert_array_equal(supervise(acts, mag[None], sup, 10, held(0.9, 0 * il)), acts)
    # the supervision first
    np.testing.assert_array_equal(supervise(acts, mag[None], 4 * il[None], 10, held(0.9)), acts)
    np.testing.assert_array_equal(supervise(np.full((1, 5), 4), mag[None], sup, 10, held(0.9)), [[4, 4, 4, 4, 10]])
    assert np.all(acts == 10)   # the caller's array is not changed

    fault = quick_plant.sampler.sample(np.random.default_rng(8), 8, cls=EvalClass.LOCAL_FAULT, relay="R5")
    fault.faults.rf_ohm[:] = 0.0
    fault.fault_step[:] = 20
    r5 = quick_plant.section.names.index("R5")
    sealed = _arm_then_reset(FeederSim(quick_plant, 60, np.random.default_rng(0)), fault, 60)
    assert np.all(sealed.trip_step[:, r5] > 20)
    free = dataclasses.replace(quick_plant, calibration=dataclasses.replace(cal, il_pu=np.zeros_like(cal.il_pu)))
    assert np.all(_arm_then_reset(FeederSim(free, 60, np.random.default_rng(0)), fault, 60).trip_step < 0)
    off = without_rules(quick_plant)   # the learners' plant: neither element
    assert not off.calibration.il_pu.any() and cal.il_pu.all()
    assert np.all(_arm_then_reset(FeederSim(off, 60, np.random.default_rng(0)), fault, 60).trip_step < 0)
    normal = quick_plant.sampler.sample(np.random.default_rng(7), 16, cls=EvalClass.NO_FAULT)
    assert np.all(_arm_then_reset(FeederSim(quick_plant, 40, np.random.default_rng(0)), normal, 40).trip_step < 0)


def test_reset_interlock_rise_tells_a_step_from_a_drift():
    """docs/relay_agent.md section 4a, ``reset_interlock_rise``: the interlock picks up only where the
    current has risen to ``il_rise`` times its slow reference (an exponential average, frozen while
    held); a current that drifts above the level with its reference never picks it up, a step does,
    the pick-up holds past the reference's memory until a decline, and ``il_rise = 0`` is the level
    and the decline test alone."""
    from trainer.relay_rules import ResetInterlock

    def run(i_pu, rise):
        lock = ResetInterlock(1, np.float32(1.2), np.float32(0.9), np.float32(rise), np.float32(1 / 64))
        mag = np.zeros((len(i_pu), 1, 6), np.float32)
        mag[:, 0, 1] = i_pu
        lock.prefill(mag[0])
        out, refs = [], []
        for n in range(len(i_pu)):
            out.append(bool(lock.step(mag[n], mag[max(n - 3, 0)])[0]))
            refs.append(float(lock.ref[0]))
        return np.array(out), np.array(refs, np.float32)

    drift = np.linspace(1.0, 1.6, 400, dtype=np.float32)          # a load's slow rise past the level
    assert not run(drift, 1.1)[0].any() and run(drift, 0.0)[0][-1]
    step = np.r_[np.full(20, 1.0), np.full(300, 1.4), np.full(20, 1.0)].astype(np.float32)
    held, refs = run(step, 1.1)
    assert not held[:20].any() and held[20:320].all() and not held[323:].any()
    assert refs[20:320].max() == refs[19] and abs(refs[-1] - 1.0) < 0.05   # frozen while held, then tracks
    small = np.r_[np.full(20, 1.3), np.full(100, 1.35)].astype(np.float32)   # a 4% step over the level
    assert not run(small, 1.1)[0].any() and run(small, 0.0)[0][20:].all()
    # float32 arithmetic, one rounding per operation: the reference by hand
    ref = np.float32(1.0)
    for i in drift[1:40]:
        ref = np.float32(ref + np.float32(np.float32(1 / 64) * np.float32(i - ref)))
    assert run(drift[:40], 1.1)[1][-1] == ref


def test_reset_interlock_voltage_hold_tells_a_clearing_from_the_dc_swing():
    """docs/relay_agent.md section 4a, ``reset_interlock_v_hold_pu``: a fall of the current under a
    voltage still held below the hold and not recovering (the one-cycle DFT's swing on a fault's
    decaying DC offset) is no clearing: the interlock keeps holding; the same fall with a phase
    voltage up by more than ``il_v_rise`` over the history, or under a voltage at or above the hold,
    or with the hold off, releases it. Absent phases (voltage 0) play no part."""
    from trainer.relay_rules import ResetInterlock

    def held(v_now, v_old, v_hold=0.9):
        lock = ResetInterlock(1, np.float32(1.2), np.float32(0.9), 0.0, 0.0, np.float32(v_hold), np.float32(0.02))
        mag, old = np.zeros((1, 6), np.float32), np.zeros((1, 6), np.float32)
        mag[0, :2], old[0, :2] = 2.0, 2.5                                 # a 20% fall, still above the level
        mag[0, 3:], old[0, 3:] = v_now, v_old
        lock.prefill(old)
        return bool(lock.step(mag, old)[0])

    assert held([0.6, 0.8, 0.85], [0.6, 0.8, 0.85])          # held down, steady: the DC swing
    assert held([0.6, 0.8, 0.0], [0.6, 0.79, 0.0])           # a rise of 0.01 pu; the absent phase left out
    assert not held([0.6, 0.83, 0.85], [0.6, 0.8, 0.85])     # a phase recovering by 0.03 pu: a clearing
    assert not held([0.95, 0.92, 0.9], [0.95, 0.92, 0.9])    # every present phase at or above the hold
    assert not held([0.95, 0.92, 0.0], [0.95, 0.92, 0.0])
    assert not held([0.6, 0.8, 0.85], [0.6, 0.8, 0.85], v_hold=0.0)   # the hold off
    assert not held([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])        # no phase present: no hold


def test_step_backstop_times_a_step_and_not_a_drift():
    """docs/relay_agent.md section 4a, the step backstop: it picks up where the current has risen to
    ``bs_rise`` times its slow reference (at or above the level ``bs_pu``), fires once it has stayed
    up (at or above ``bs_drop`` times the frozen reference) for ``bs_delay`` samples, and starts over
    when the current falls back; a drift that the reference follows, a current under the level and
    ``bs_pu = 0`` never pick it up. float32 throughout."""
    from trainer.relay_rules import StepBackstop

    def run(i_seq, bs_pu=0.3, delay=20):
        bs = StepBackstop(1, np.float32(bs_pu), np.float32(1.3), np.float32(1.15), np.float32(1 / 64), delay)
        mag = np.zeros((1, 6), np.float32)
        mag[0, 0] = i_seq[0]
        bs.prefill(mag)
        fires, refs = [], []
        for i in i_seq:
            mag[0, 1] = i                                   # the largest phase decides
            fires.append(bool(bs.step(mag)[0]))
            refs.append(bs.ref[0])
        return np.array(fires), refs

    step = [1.0] * 10 + [1.5] * 30
    fires, refs = run(step)
    assert not fires[:29].any() and fires[29:].all()        # picked at sample 10, fires 20 samples on
    assert refs[-1] == refs[9]                               # frozen while picked
    back = [1.0] * 10 + [1.5] * 15 + [1.1] * 3 + [1.5] * 25  # a fall under 1.15 x ref: the timer starts over
    fires, _ = run(back)
    assert not fires[:47].any() and fires[47:].all()
    hover = [1.0] * 10 + [1.5] * 5 + [1.2] * 30              # down to 1.2 x ref: still picked (drop-out 1.15)
    assert run(hover)[0][29:].all()
    drift = list(np.linspace(1.0, 3.0, 400))                 # tripled, but the reference follows
    assert not run(drift)[0].any()
    assert not run([0.1] * 10 + [0.2] * 40)[0].any()         # under the level (a dead line's noise)
    assert not run(step, bs_pu=0.0)[0].any()                 # off


def test_step_backstop_trips_relays_deciding_by_actions(quick_plant):
    """The simulator applies a relay's step backstop to the relays deciding by actions (the learned
    relays, their teacher): a fault under a relay that only holds trips it ``bs_delay`` samples after
    its current stepped up, and the trip is counted as the backstop's; normal operation never trips;
    the conventional baselines (direct trips), ``backstop_rise = 0`` and ``without_rules`` go
    without it."""
    from dataclasses import replace

    from trainer.setup import rules_calibration, without_rules

    names = quick_plant.section.names
    r2 = names.index("R2")
    cal = quick_plant.calibration
    on_at = {names[i] for i in np.flatnonzero(cal.bs_pu)}
    assert on_at == set(quick_plant.agent.backstop_relays) == {"R2", "R3"}   # the preset
    assert cal.bs_pu[r2] == np.float32(quick_plant.agent.backstop_level_mult * cal.i_peak_pu[r2])
    assert list(cal.bs_delay_steps[[r2, names.index("R3")]]) == [12 * 16, 16 * 16]   # 4 + 4 per level
    only_r2 = np.where(np.arange(len(names)) == r2, cal.bs_pu, np.float32(0))
    on = replace(quick_plant, calibration=replace(cal, bs_pu=only_r2, bs_delay_steps=np.full(len(names), 24)))
    fault = quick_plant.sampler.sample(np.random.default_rng(8), 8, cls=EvalClass.LOCAL_FAULT, relay="R2")
    fault.faults.rf_ohm[:] = 0.0
    fault.fault_step[:] = 20
    normal = quick_plant.sampler.sample(np.random.default_rng(7), 8, cls=EvalClass.NO_FAULT)
    hold = np.zeros((8, len(names)), np.int64)

    def run(plant, scen, direct=False):
        sim = FeederSim(plant, 80, np.random.default_rng(0))
        sim.reset(scen)
        for _ in range(80):
            sim.step(None, np.zeros_like(hold, bool)) if direct else sim.step(hold)
        return sim

    sim = run(on, fault)
    t = sim.trip_step
    assert np.all((t[:, r2] >= 20 + 24 - 1) & (t[:, r2] <= 20 + 24 + 4))   # picked within the DFT's first samples
    assert np.all(np.delete(t, r2, axis=1) < 0)
    assert np.array_equal(sim.backstop_tripped, t >= 0)
    assert np.all(run(quick_plant, normal).trip_step < 0)
    assert np.all(run(on, fault, direct=True).trip_step < 0)
    assert np.all(run(without_rules(on), fault).trip_step < 0)
    off = replace(quick_plant.agent, backstop_rise=0.0)
    assert not rules_calibration(replace(quick_plant, agent=off)).bs_pu.any()


def _bolted_in_r4_zone(plant, seed: int):
    """4 local-fault episodes of R4's zone (seed ``seed``), made bolted (0 ohm) and incepted at sample 20."""
    scen = plant.sampler.sample(np.random.default_rng(seed), 4, cls=EvalClass.LOCAL_FAULT, relay="R4")
    scen.faults.rf_ohm[:] = 0.0
    scen.fault_step[:] = 20
    return scen


def _scripted_trips(plant, scen, steps: int, acts, trips=lambda n: None) -> np.ndarray:
    """``FeederSim.trip_step`` (B, R) of ``scen`` over ``steps`` samples, the relays acting ``acts(n)``
    ((R,) int, every episode alike) with direct trips ``trips(n)`` ((R,) bool; None: none) at sample n."""
    sim = FeederSim(plant, steps, np.random.default_rng(0))
    sim.reset(scen)
    shape = (sim.B, sim.R)
    for n in range(steps):
        a, t = np.broadcast_to(acts(n), shape).copy(), trips(n)
        sim.step(a) if t is None else sim.step(a, np.broadcast_to(t, shape))
    return sim.trip_step


def test_decline_reset_resets_a_counting_relay_on_a_fall(quick_plant):
    """Section 4a's decline reset: a counting relay's action becomes reset where its largest phase
    current has fallen below ``dr_rel`` times its value three samples back (float32 product), not at a
    relay that is not counting, not on a smaller fall, not with ``dr_rel = 0``; the simulator applies it
    from the calibration at the ``decline_reset_relays``, and ``without_rules`` turns it off."""
    from dataclasses import replace

    from trainer.relay_rules import decline_reset
    from trainer.setup import rules_calibration, without_rules

    mag, old = np.zeros((4, 6), np.float32), np.zeros((4, 6), np.float32)
    old[:, 0] = 2.0
    mag[:, 2] = [1.6, 1.8, 1.6, 1.6]                # 0.8 and 0.9 times three samples back
    armed = np.array([True, True, False, True])
    dr = np.array([0.85, 0.85, 0.85, 0.0], np.float32)
    out = decline_reset(np.array([3, 0, 0, 0]), mag, old, armed, dr, 10)
    assert out.tolist() == [10, 0, 0, 0]
    names = quick_plant.section.names
    at_r2 = [np.float32(0.85) if r == "R2" else 0.0 for r in names]
    assert quick_plant.calibration.dr_rel.tolist() == at_r2            # the presets: on at R2, 0.85
    off = replace(quick_plant.agent, decline_reset_rel=0.0)
    assert not rules_calibration(replace(quick_plant, agent=off)).dr_rel.any()
    on = replace(quick_plant.agent, decline_reset_rel=0.85)
    cal = rules_calibration(replace(quick_plant, agent=on))
    assert cal.dr_rel.tolist() == at_r2
    plant = replace(quick_plant, agent=on, calibration=cal)
    assert not without_rules(plant).calibration.dr_rel.any()
    with pytest.raises(ValueError, match="decline_reset_relays names 'R9'"):
        rules_calibration(replace(quick_plant, agent=replace(on, decline_reset_relays=("R9",))))
    # in the simulator: R2 set counting (counter 9) by a bolted fault in R4's zone that R4 clears at
    # sample 40: with the decline reset R2 resets on its current's fall, without it it trips
    r2, r4 = names.index("R2"), names.index("R4")
    scen = _bolted_in_r4_zone(quick_plant, 8)

    def r2_trips(p):
        return _scripted_trips(p, scen, 120, lambda n: np.eye(len(names), dtype=np.int64)[r2] * (9 if n == 24 else 0),
                               lambda n: np.eye(len(names), dtype=bool)[r4] if n == 40 else None)[:, r2]

    assert np.all(r2_trips(without_rules(plant)) >= 0)
    assert np.all(r2_trips(replace(plant, calibration=replace(cal, sup_pu=np.zeros_like(cal.sup_pu),
                                                              il_pu=np.zeros_like(cal.il_pu),
                                                              bs_pu=np.zeros_like(cal.bs_pu)))) < 0)


def test_monotone_countdown_keeps_an_armed_count(quick_plant):
    """Section 4a's monotone countdown: a counting relay's "set k" at or above the units still to run
    (``k * tick >= counter * tick - phase``: a set to the count itself would hold it) becomes
    countdown; a set below them, a reset, an idle relay and a relay without it are left alone. The
    simulator applies it from the calibration at the ``monotone_countdown_relays`` (the presets:
    every relay), and ``without_rules`` turns it off."""
    from dataclasses import replace

    from trainer.relay_rules import monotone_countdown
    from trainer.setup import rules_calibration, without_rules

    a = np.array([5, 3, 3, 2, 10, 5, 5])
    counter, phase = np.array([3, 3, 3, 3, 3, 0, 3]), np.array([1, 0, 1, 2, 1, 0, 1])
    active = np.array([True, True, True, True, True, False, True])
    on = np.array([True] * 6 + [False])
    assert monotone_countdown(a, counter, phase, active, 4, on).tolist() == [0, 0, 0, 2, 10, 5, 5]
    assert monotone_countdown(a, counter, 0 * phase, active, 1, on).tolist() == [0, 0, 0, 2, 10, 5, 5]  # tick 1
    names = quick_plant.section.names
    assert quick_plant.calibration.mc_on.all()                           # the presets: every relay
    assert not without_rules(quick_plant).calibration.mc_on.any()
    some = replace(quick_plant.agent, monotone_countdown_relays=("R4",))
    assert rules_calibration(replace(quick_plant, agent=some)).mc_on.tolist() == [r == "R4" for r in names]
    with pytest.raises(ValueError, match="monotone_countdown_relays names 'R9'"):
        rules_calibration(replace(quick_plant, agent=replace(some, monotone_countdown_relays=("R9",))))
    # in the simulator: R4 under a bolted fault in its zone sets its counter to 2 at every step from
    # sample 24: kept, it trips 2 counter units later; without the rule it re-arms for ever
    r4, tick = names.index("R4"), quick_plant.agent.tick
    scen = _bolted_in_r4_zone(quick_plant, 9)

    def r4_trips(p):
        return _scripted_trips(p, scen, 80, lambda n: np.eye(len(names), dtype=np.int64)[r4] * 2 * (n >= 24))[:, r4]

    assert np.all(r4_trips(quick_plant) == 24 + 2 * tick)
    assert np.all(r4_trips(without_rules(quick_plant)) < 0)
