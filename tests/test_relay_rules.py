"""The relay agent's parts (trainer/frontend.py, observation.py, counter.py, breaker.py, rewards.py and
agent.py) against docs/relay_agent.md."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from trainer.agent import AgentConfig
from trainer.breaker import Breaker
from trainer.counter import CounterMachine
from trainer.frontend import FrontEnd, dft_coefficients, k_channel, magnitude_pu
from trainer.observation import History, build_observation
from trainer.rewards import BACKUP, MAIN, OUTSIDE, RewardConfig, reward

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------------
# Plain scalar statement of the counter and breaker rules, formulated independently of the
# pseudocode: "a set action k at step s arms a timer; the trip is issued at the step where the
# number of countdown actions since the last set reaches k * tick, unless a set or reset came in
# between; after the trip nothing changes".
# --------------------------------------------------------------------------------------------------

def scalar_counter(actions, tick):
    """Per step: (trip, counter, active, phase, tripped) after the step's action."""
    out = []
    armed_k = None  # value of the last set, None when idle
    countdowns = 0
    tripped = False
    for a in actions:
        trip = False
        if not tripped:
            if 1 <= a <= 9:
                armed_k, countdowns = a, 0
            elif a == 10:
                armed_k, countdowns = None, 0
            elif a == 0 and armed_k is not None:
                countdowns += 1
                if countdowns == armed_k * tick:
                    trip, tripped = True, True
                    armed_k, countdowns = None, 0
        if armed_k is None:
            counter, active, phase = 0, False, 0
        else:
            counter, active, phase = armed_k - countdowns // tick, True, countdowns % tick
        out.append((trip, counter, active, phase, tripped))
    return out


def scalar_breaker(trips, op_steps, stuck):
    """Per step n: (closed as reported at step n+1, opens at step n, failure known at step n)."""
    first = next((n for n, t in enumerate(trips) if t), None)
    out = []
    for n in range(len(trips)):
        opened_by_n = first is not None and not stuck and first + op_steps <= n
        opens_now = first is not None and not stuck and first + op_steps == n
        failed = first is not None and stuck and first + op_steps <= n
        out.append((not opened_by_n, opens_now, failed))
    return out


action_st = st.one_of(st.just(0), st.just(0), st.just(0), st.integers(1, 3), st.integers(0, 10))


@settings(max_examples=300, deadline=None)
@given(
    seqs=st.lists(st.lists(action_st, min_size=40, max_size=40), min_size=1, max_size=5),
    tick=st.integers(1, 3),
    op_steps=st.integers(0, 5),
    stuck_bits=st.lists(st.booleans(), min_size=5, max_size=5),
)
def test_counter_and_breaker_match_scalar_rules(seqs, tick, op_steps, stuck_bits):
    b = len(seqs)
    acts = np.array(seqs, dtype=np.int64)  # (B, T)
    stuck = np.array(stuck_bits[:b])
    cm = CounterMachine(b, tick)
    brk = Breaker(b, op_steps)
    hist = History(b, 4)
    hist.prefill(np.zeros((b, 6), np.float32))
    ref_c = [scalar_counter(s, tick) for s in seqs]
    trips_ref = [[r[0] for r in rc] for rc in ref_c]
    ref_b = [scalar_breaker(t, op_steps, bool(stuck[i])) for i, t in enumerate(trips_ref)]
    prev_closed = np.ones(b, dtype=bool)
    prev_counter = np.zeros(b, dtype=np.int64)
    prev_phase = np.zeros(b, dtype=np.int64)
    for n in range(acts.shape[1]):
        obs = build_observation(hist, brk.closed, cm.remaining())
        # observation of step n shows the status after step n-1: the counter less the elapsed phase
        assert np.array_equal(obs[:, 24], prev_closed.astype(np.float32))
        remaining = prev_counter.astype(np.float32) - prev_phase.astype(np.float32) / np.float32(tick)
        assert np.array_equal(obs[:, 25], remaining)
        trip = cm.step(acts[:, n])
        brk.command(trip, n, stuck)
        opens = brk.opens_now(n)
        for i in range(b):
            t, counter, active, phase, tripped = ref_c[i][n]
            assert trip[i] == t
            assert cm.counter[i] == counter and cm.active[i] == active
            assert cm.phase[i] == phase and cm.tripped[i] == tripped
            closed, opens_ref, failed = ref_b[i][n]
            assert brk.closed[i] == closed
            assert opens[i] == opens_ref
            assert brk.failed[i] == failed
        prev_closed = brk.closed.copy()
        prev_counter = cm.counter.copy()
        prev_phase = cm.phase.copy()


def test_fastest_trip_is_set1_then_countdown():
    cm = CounterMachine(1, 1)
    assert not cm.step(np.array([1]))[0]
    assert cm.counter[0] == 1
    assert cm.step(np.array([0]))[0]
    assert cm.tripped[0] and cm.counter[0] == 0
    # latched: later actions are ignored
    assert not cm.step(np.array([1]))[0] and cm.counter[0] == 0 and not cm.active[0]


def test_tick_scales_delay():
    cm = CounterMachine(1, tick=3)
    cm.step(np.array([2]))
    trips = [bool(cm.step(np.array([0]))[0]) for _ in range(6)]
    assert trips == [False] * 5 + [True]


def test_counter_reset_mask():
    cm = CounterMachine(3, 1)
    cm.step(np.array([1, 1, 5]))
    cm.step(np.array([0, 0, 0]))
    cm.reset(np.array([True, False, False]))
    assert list(cm.tripped) == [False, True, False]
    assert list(cm.counter) == [0, 0, 4]


@pytest.mark.parametrize("bad", [11, -1, 100])
def test_invalid_action_raises(bad):
    cm = CounterMachine(2, 1)
    with pytest.raises(ValueError, match="invalid action"):
        cm.step(np.array([0, bad]))


def test_non_integer_action_raises():
    cm = CounterMachine(1, 1)
    with pytest.raises(ValueError):
        cm.step(np.array([2.5]))
    with pytest.raises(ValueError):
        cm.step(np.array([0, 1]))


def test_breaker_op_steps_timing():
    brk = Breaker(2, op_steps=3)
    stuck = np.array([False, True])
    for n in range(10):
        brk.command(np.array([n == 2, n == 2]), n, stuck)
        if n < 5:
            assert brk.closed.all() and not brk.failed.any()
        else:
            assert list(brk.closed) == [False, True]
            assert list(brk.failed) == [False, True]
        assert list(brk.opens_now(n)) == [n == 5, False]
    brk.reset()
    brk.command(np.array([False, False]), 0, stuck)
    assert brk.closed.all() and not brk.failed.any()


# --------------------------------------------------------------------------------------------------
# Front end
# --------------------------------------------------------------------------------------------------

def test_dft_coefficients_q14():
    c, s = dft_coefficients(16)
    assert c.dtype == np.int64 and s.dtype == np.int64
    assert c[0] == 16384 and s[0] == 0
    assert c[4] == 0 and s[4] == 16384 and c[8] == -16384 and s[12] == -16384
    assert c[2] == 11585 and s[2] == 11585  # 16384 / sqrt 2 = 11585.24
    assert c[1] == 15137 and s[1] == 6270  # 15136.9, 6269.99
    for n in (8, 12, 16, 20, 32):
        c, s = dft_coefficients(n)
        for k in range(n):
            assert c[k] == round(16384 * math.cos(2 * math.pi * k / n))
            assert s[k] == round(16384 * math.sin(2 * math.pi * k / n))


def adc(x, fs):
    return np.clip(np.round(x / fs * 32767), -32768, 32767).astype(np.int16)


def scalar_pu(ring_col, k, n):
    """Python-int reference of the doc's arithmetic for one channel."""
    c, s = dft_coefficients(n)
    re = sum(int(ring_col[j]) * int(c[j]) for j in range(n))
    im = sum(int(ring_col[j]) * int(s[j]) for j in range(n))
    mag = math.sqrt(float(re) * float(re) + float(im) * float(im))
    return np.float32(mag * k)


def test_sliding_update_bit_exact_against_full_sum_and_scalar():
    rng = np.random.default_rng(1)
    b, n = 3, 16
    k = rng.uniform(1e-9, 1e-6, (b, 6))
    k[:, 2] = 0.0  # absent channel
    fe = FrontEnd(k, n)
    codes = rng.integers(-32768, 32768, (b, n, 6)).astype(np.int16)
    codes[0, :, 0] = -32768
    fe.prefill(codes, n0=0)
    for step in range(50):
        c = rng.integers(-32768, 32768, (b, 6)).astype(np.int16)
        if step % 7 == 0:
            c[:] = 32767
        pu = fe.step(step, c)
        assert pu.dtype == np.float32
        assert np.array_equal(pu, magnitude_pu(fe.ring, k))
        assert np.array_equal(pu.view(np.uint32), fe.magnitude().view(np.uint32))
        assert np.all(pu[:, 2] == 0)
        if step % 10 == 0:
            for i in range(b):
                for ch in range(6):
                    assert pu[i, ch] == scalar_pu(fe.ring[i, :, ch], k[i, ch], n)


def test_ring_index_is_sample_mod_n():
    n = 8
    fe = FrontEnd(np.full(6, 1e-6), n)
    codes = np.arange(n * 6, dtype=np.int16).reshape(1, n, 6)
    fe.prefill(codes, n0=5)  # samples -3..4 -> slots 5,6,7,0,1,2,3,4
    assert np.array_equal(fe.ring[0, 5], codes[0, 0])
    assert np.array_equal(fe.ring[0, 4], codes[0, n - 1])
    fe.step(13, np.full((1, 6), 99, np.int16))
    assert np.all(fe.ring[0, 13 % n] == 99)


def sine_codes(rms, phase, fs, n, start, stop, rms2=None, n_step=None):
    t = np.arange(start, stop)
    amp = np.full(t.shape, rms * math.sqrt(2))
    if rms2 is not None:
        amp[t >= n_step] = rms2 * math.sqrt(2)
    return adc(amp * np.sin(2 * math.pi * t / n + phase), fs)


@settings(max_examples=60, deadline=None)
@given(
    rms=st.floats(5.0, 700.0),
    phase=st.floats(0.0, 2 * math.pi),
    n=st.sampled_from([8, 12, 16, 20, 32]),
    n0=st.integers(-20, 40),
)
def test_pure_sine_gives_rms_in_per_unit(rms, phase, n, n0):
    fs, nom = 1000.0, 300.0
    k = k_channel(np.full(6, fs), np.full(6, nom), n)
    fe = FrontEnd(k, n)
    codes = sine_codes(rms, phase, fs, n, n0 - n, n0 + 3 * n)
    six = np.repeat(codes[:, None], 6, axis=1)  # (T, 6)
    pre = fe.prefill(six[None, :n], n0)
    lsb_pu = fs / 32767 / nom  # one code (peak) in per unit of RMS, with margin
    tol = lsb_pu + 1e-4 * rms / nom
    assert np.all(np.abs(pre - rms / nom) <= tol)
    for j, s in enumerate(range(n0, n0 + 3 * n)):
        pu = fe.step(s, six[None, n + j])
        assert np.all(np.abs(pu - rms / nom) <= tol), (pu, rms / nom)


def test_step_change_settles_in_one_cycle():
    n, fs, nom = 16, 1000.0, 100.0
    k = k_channel(np.full(6, fs), np.full(6, nom), n)
    fe = FrontEnd(k, n)
    n1 = 40
    codes = sine_codes(100.0, 0.3, fs, n, -n, 100, rms2=500.0, n_step=n1)
    six = np.repeat(codes[:, None], 6, axis=1)
    fe.prefill(six[None, :n], 0)
    tol = fs / 32767 / nom + 1e-4 * 5
    out = np.array([fe.step(s, six[None, n + s])[0, 0] for s in range(100)])
    assert np.all(np.abs(out[:n1] - 1.0) <= tol)
    assert np.all(np.abs(out[n1 + n - 1:] - 5.0) <= tol)  # full cycle of new samples at n1+N-1
    mid = out[n1:n1 + n - 1]
    assert np.all(mid > 1.0 + tol) and np.all(mid < 5.0 - tol)


def test_k_channel_formula_and_absent():
    k = k_channel([1000.0, 0.0], [300.0, 300.0], 16)
    assert k[0] == 2 * 1000.0 / (16 * 16384 * 32767 * math.sqrt(2) * 300.0)
    assert k[1] == 0.0


# --------------------------------------------------------------------------------------------------
# History and observation
# --------------------------------------------------------------------------------------------------

def test_history_and_observation_layout():
    h = History(2, 4)
    pre = np.arange(12, dtype=np.float32).reshape(2, 6)
    h.prefill(pre)
    obs = build_observation(h, np.array([True, False]), np.array([0, 9]))
    assert obs.shape == (2, 26) and obs.dtype == np.float32
    assert np.array_equal(obs[:, :24].reshape(2, 4, 6), np.repeat(pre[:, None], 4, axis=1))
    assert list(obs[:, 24]) == [1.0, 0.0] and list(obs[:, 25]) == [0.0, 9.0]
    for j in range(1, 6):
        h.push(pre + 100 * j)
    obs = build_observation(h, np.array([True, True]), np.array([3, 3]))
    # oldest first: pu(n-3) .. pu(n)
    for slot, j in enumerate((2, 3, 4, 5)):
        assert np.array_equal(obs[:, 6 * slot:6 * slot + 6], pre + 100 * j)
    h.prefill(np.zeros((2, 6), np.float32), mask=np.array([False, True]))
    assert np.all(h.values[1] == 0) and np.array_equal(h.values[0, -1], pre[0] + 500)


# --------------------------------------------------------------------------------------------------
# Rewards
# --------------------------------------------------------------------------------------------------

O, M, BK = OUTSIDE, MAIN, BACKUP
REWARD_CASES = [
    # fault_present, zone, primary_failed, trip, expected
    (False, O, False, True, -150.0), (False, O, False, False, 3.0),
    (False, M, False, True, -150.0), (False, M, False, False, 3.0),  # before inception / cleared
    (False, BK, True, True, -150.0), (False, BK, True, False, 3.0),
    (True, M, False, True, 120.0), (True, M, False, False, -3.0),
    (True, M, True, True, 120.0), (True, M, True, False, -3.0),
    (True, BK, True, True, 100.0), (True, BK, True, False, -2.0),
    (True, BK, False, True, -150.0), (True, BK, False, False, 5.0),
    (True, O, False, True, -150.0), (True, O, False, False, 5.0),
    (True, O, True, True, -150.0), (True, O, True, False, 5.0),
]


@pytest.mark.parametrize("fp,zone,pf,trip,expected", REWARD_CASES)
def test_reward_table(fp, zone, pf, trip, expected):
    r = reward(RewardConfig(), np.array([zone]), np.array([fp]), np.array([pf]), np.array([trip]))
    assert r.dtype == np.float32 and r[0] == expected


def test_reward_batched_all_cases():
    fp, zone, pf, trip, exp = (np.array(c) for c in zip(*REWARD_CASES, strict=True))
    r = reward(RewardConfig(), zone, fp, pf, trip)
    assert np.array_equal(r, exp.astype(np.float32))


def test_reward_custom_config_and_bad_zone():
    cfg = RewardConfig(backup_trip=7.0, outside_hold=1.5)
    r = reward(cfg, np.array([BK, BK]), np.array([True, True]), np.array([True, False]),
               np.array([True, False]))
    assert list(r) == [7.0, 1.5]
    with pytest.raises(ValueError, match="zone"):
        reward(cfg, np.array([3]), np.array([True]), np.array([False]), np.array([False]))


def test_backup_reward_before_and_after_primary_breaker_failure():
    """Primary trips at step 10 into a stuck breaker (op 2): failure known at step 12."""
    cfg = RewardConfig()
    primary = Breaker(1, op_steps=2)
    holds, trips = [], []
    for n in range(20):
        primary.command(np.array([n == 10]), n, np.array([True]))
        z, fp, pf = np.array([BK]), np.array([True]), primary.failed
        holds.append(float(reward(cfg, z, fp, pf, np.array([False]))[0]))
        trips.append(float(reward(cfg, z, fp, pf, np.array([True]))[0]))
    assert holds == [5.0] * 12 + [-2.0] * 8
    assert trips == [-150.0] * 12 + [100.0] * 8


# --------------------------------------------------------------------------------------------------
# Configs
# --------------------------------------------------------------------------------------------------

def test_configs_match_paper_toml():
    from nestrelay.config import load_config

    cfg = load_config(ROOT / "configs" / "product.toml").data
    paper = load_config(ROOT / "configs" / "paper.toml").data
    assert RewardConfig.from_mapping(paper["reward"]) == RewardConfig()
    assert AgentConfig.from_mapping(paper["agent"]) == AgentConfig()
    # Table III, plus the beyond-the-paper arm cost the product preset sets (the default 0 is the paper)
    assert RewardConfig.from_mapping(cfg["reward"]) == RewardConfig(arm_cost=cfg["reward"]["arm_cost"])
    # Table I/II, plus the counter unit, input grid and through-fault floor the preset sets (the
    # defaults are the paper's)
    beyond = {k: cfg["agent"][k] for k in ("tick", "input_levels", "through_fault_clip_frac",
                                               "supervision_mult", "reset_interlock_mult", "reset_interlock_rise",
                                               "backstop_rise", "decline_reset_rel")}
    for key in ("backstop_relays", "decline_reset_relays", "monotone_countdown_relays"):
        beyond[key] = tuple(cfg["agent"][key])
    beyond["supervision_mult_relay"] = cfg["agent"]["supervision_mult_relay"]
    assert AgentConfig.from_mapping(cfg["agent"]) == AgentConfig(**beyond)
    a = AgentConfig()
    assert a.n_obs == 26 and a.n_magnitudes == 24 and a.n_actions == 11 and a.op_steps(16) == 0
    assert AgentConfig(breaker_op_cycles=3.0).op_steps(16) == 48
    assert AgentConfig(breaker_op_cycles=0.1).op_steps(16) == 2  # rounded up, never early
    quick = load_config(ROOT / "configs" / "quick.toml").data
    keys = {"obs_clip", "norm_std_floor_i_pu", "norm_std_floor_v_pu"}
    assert keys <= set(quick["agent"]) and set(cfg["agent"]) == set(quick["agent"])
    assert AgentConfig.from_mapping({"obs_clip": 12, "norm_std_floor_i_pu": 0.1}).obs_clip == 12
    floors = AgentConfig(norm_std_floor_i_pu=2.0, norm_std_floor_v_pu=0.5, history=2).std_floors()
    assert floors.tolist() == [2.0, 2.0, 2.0, 0.5, 0.5, 0.5] * 2


@pytest.mark.parametrize("kw,key", [
    ({"history": 0}, "history"), ({"tick": 1.5}, "tick"), ({"counter_max": True}, "counter_max"),
    ({"breaker_op_cycles": -1.0}, "breaker_op_cycles"),
    ({"breaker_op_cycles": float("nan")}, "breaker_op_cycles"),
    ({"obs_clip": 0.0}, "obs_clip"), ({"obs_clip": -1.0}, "obs_clip"),
    ({"obs_clip": float("inf")}, "obs_clip"), ({"obs_clip": float("nan")}, "obs_clip"),
    ({"obs_clip": True}, "obs_clip"), ({"obs_clip": "24"}, "obs_clip"),
    ({"norm_std_floor_i_pu": 0.0}, "norm_std_floor_i_pu"), ({"norm_std_floor_v_pu": -0.05}, "norm_std_floor_v_pu"),
    ({"norm_std_floor_i_pu": float("inf")}, "norm_std_floor_i_pu"),
    ({"input_levels": 128}, "input_levels"), ({"input_levels": -1}, "input_levels"),
    ({"input_levels": 12.0}, "input_levels"), ({"input_levels": True}, "input_levels"),
    ({"through_fault_clip_frac": -0.1}, "through_fault_clip_frac"),
    ({"through_fault_clip_frac": 1.5}, "through_fault_clip_frac"),
    ({"through_fault_clip_frac": "x"}, "through_fault_clip_frac"),
    ({"supervision_mult": -0.1}, "supervision_mult"), ({"supervision_mult": float("inf")}, "supervision_mult"),
    ({"supervision_mult": True}, "supervision_mult"),
    ({"supervision_mult_relay": {"R3": -1.0}}, "supervision_mult_relay"),
    ({"supervision_mult_relay": {"R3": float("nan")}}, "supervision_mult_relay"),
    ({"supervision_mult_relay": {"R3": True}}, "supervision_mult_relay"),
    ({"supervision_mult_relay": ["R3"]}, "supervision_mult_relay"),
    ({"reset_interlock_mult": True}, "reset_interlock_mult"), ({"reset_interlock_mult": -1.0}, "reset_interlock_mult"),
    ({"reset_interlock_mult": float("inf")}, "reset_interlock_mult"),
    ({"reset_interlock_rel": 0.0}, "reset_interlock_rel"), ({"reset_interlock_rel": 1.5}, "reset_interlock_rel"),
    ({"reset_interlock_rel": float("nan")}, "reset_interlock_rel"),
    ({"reset_interlock_rel": True}, "reset_interlock_rel"),
    ({"reset_interlock_rise": -0.5}, "reset_interlock_rise"),
    ({"reset_interlock_rise": float("nan")}, "reset_interlock_rise"),
    ({"reset_interlock_rise": True}, "reset_interlock_rise"),
    ({"reset_interlock_v_hold_pu": -0.1}, "reset_interlock_v_hold_pu"),
    ({"reset_interlock_v_hold_pu": float("nan")}, "reset_interlock_v_hold_pu"),
    ({"reset_interlock_v_hold_pu": True}, "reset_interlock_v_hold_pu"),
    ({"reset_interlock_v_rise_pu": -0.01}, "reset_interlock_v_rise_pu"),
    ({"reset_interlock_v_rise_pu": float("inf")}, "reset_interlock_v_rise_pu"),
    ({"reset_interlock_v_rise_pu": "0.02"}, "reset_interlock_v_rise_pu"),
    ({"reset_interlock_memory_cycles": 0}, "reset_interlock_memory_cycles"),
    ({"reset_interlock_memory_cycles": float("inf")}, "reset_interlock_memory_cycles"),
    ({"backstop_relays": "R2"}, "backstop_relays"), ({"backstop_relays": [2]}, "backstop_relays"),
    ({"backstop_rise": -1.0}, "backstop_rise"), ({"backstop_rise": float("nan")}, "backstop_rise"),
    ({"backstop_rise": True}, "backstop_rise"), ({"backstop_drop": 0.0}, "backstop_drop"),
    ({"backstop_rise": 1.3, "backstop_drop": 1.4}, "must not exceed backstop_rise"),
    ({"backstop_level_mult": -0.1}, "backstop_level_mult"), ({"backstop_memory_cycles": 0}, "backstop_memory_cycles"),
    ({"backstop_delay_cycles": float("inf")}, "backstop_delay_cycles"),
    ({"backstop_grade_cycles": -1}, "backstop_grade_cycles"),
    ({"decline_reset_relays": "R2"}, "decline_reset_relays"),
    ({"monotone_countdown_relays": "R2"}, "monotone_countdown_relays"),
    ({"monotone_countdown_relays": [1]}, "monotone_countdown_relays"),
    ({"decline_reset_rel": 1.0}, "decline_reset_rel"),
    ({"decline_reset_rel": -0.1}, "decline_reset_rel"), ({"decline_reset_rel": True}, "decline_reset_rel"),
])
def test_agent_config_validation(kw, key):
    with pytest.raises(ValueError, match=key):
        AgentConfig(**kw)


def test_config_unknown_key_and_bad_reward():
    with pytest.raises(ValueError, match="tik"):
        AgentConfig.from_mapping({"tik": 2})
    with pytest.raises(ValueError, match="main_trip"):
        RewardConfig(main_trip="x")
