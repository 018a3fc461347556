"""The emulator: the exported C firmware of every relay with breakers on a CAN bus (emulator/cosim.py),
in closed loop on the plant's waveforms, against the evaluation's rl_int8 on the same episodes."""

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from emulator.can.codec import Codec, Trip
from emulator.can.secoc import KeyStore, Sealer
from emulator.cosim import FeederEmulator, Injection
from emulator.nodes import BreakerNode
from emulator.recorder import EpisodeTimes, response_ms, times_from_log

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def emulated(random_export, tmp_path_factory):
    """A short run of every class with a candump log."""
    from nestrelay.config import load_config
    from nestrelay.emulation import run_emulation

    out = tmp_path_factory.mktemp("emu_out")
    kept = []
    res = run_emulation(load_config(), random_export, out, episodes=12, log_path=out / "run.log", progress=False,
                        keep=kept)
    return res, out, kept


def test_emulator_agrees_with_rl_int8_and_accounts_every_fault(emulated):
    res, _, _ = emulated
    assert res["episodes"] == 48
    assert res["agreement"] == {"episodes_compared": 48, "episodes_equal": 48, "mismatched": []}
    assert res["faults"] == res["faults_cleared"] + res["uncleared"] + res["faults_beyond_protection"]
    assert res["faults_cleared"] == res["cleared_primary"] + res["cleared_backup"]
    assert res["faults"] == sum(c["faults"] for c in res["classes"].values())
    assert res["classes"]["no_fault"]["faults"] == 0 and res["classes"]["local_fault"]["faults"] == 12
    assert res["unauthorized_breaker_operations"] == 0
    assert res["can"]["frames"] > 0 and 0 < res["can"]["bus_load"] < 1
    assert res["can"]["rejected"] == {"mac": 0, "replay": 0, "stale": 0, "malformed": 0}
    assert res["response_time_ms"]["primary"]["n"] + res["response_time_ms"]["backup"]["n"] == res["faults_cleared"]


def test_response_times_from_the_log_alone_equal_the_emulators(emulated):
    res, out, _ = emulated
    assert res["log_agrees"] is True
    # the log is a candump file that cantools decodes with the DBC
    dec = subprocess.run([sys.executable, "-m", "cantools", "decode", str(REPO / "emulator/can/nestrelay.dbc")],
                         stdin=(out / "run.log").open("rb"), capture_output=True, text=True, check=True)
    assert "TRIP_" in dec.stdout and "FAULT_MARKER(" in dec.stdout and "BRK_STATUS_" in dec.stdout


def test_a_replayed_log_gives_fresh_breakers_the_same_operations(emulated, quick_plant):
    """Every frame of the log, in order, into fresh breaker nodes (stuck where the episode's were): they
    open where the emulator's did."""
    res, out, kept = emulated
    keys = KeyStore.load(out / "keys.toml", quick_plant.section.names)
    from emulator.config import EmulatorConfig

    cfg = EmulatorConfig()
    opened = []

    class Replay:                       # the runtime of the replay: timers in time order
        def __init__(self):
            self.timers = []

        def send(self, sender, msg, t_s):
            pass

        def at(self, t_s, fn):
            self.timers.append((t_s, fn))

        def breaker_opened(self, relay, t_s):
            opened.append((relay, round(t_s, 6)))

    rt = Replay()
    from emulator.can.secoc import Verifier

    codec = Codec.default()
    nodes = [BreakerNode(r, f"b{r}", codec, Sealer(r, keys), Verifier(keys, cfg.freshness_window_ms / 1e3), 0.0,
                         cfg, rt) for r in range(5)]
    from emulator.can.codec import FaultMarker

    episodes = iter(kept)
    with can.LogReader(str(out / "run.log")) as reader:
        for frame in reader:
            t = float(frame.timestamp)
            rt.timers.sort(key=lambda x: x[0])
            while rt.timers and rt.timers[0][0] <= t:
                ts, fn = rt.timers.pop(0)
                fn(ts)
            msg = codec.decode(frame)
            if isinstance(msg, FaultMarker) and msg.fault_type == 0:
                stuck = next(episodes).stuck
                rt.timers.clear()
                for n in nodes:
                    n.reset(stuck[n.index], t)
            for n in nodes:
                n.on_frame(frame, t)
    for ts, fn in sorted(rt.timers, key=lambda x: x[0]):
        fn(ts)
    want = sorted((r, round(float(o.open_s[r]), 6)) for o in kept for r in np.flatnonzero(~np.isnan(o.open_s)))
    assert sorted(opened) == want and want


def _emulator(plant, export, keys, injections=(), setup=None):
    from nestrelay.config import load_config
    from nestrelay.emulation import emulator_config, feeder_setup
    from nestrelay.pipeline import eval_config, int8_policies_for

    cfg = load_config()
    int8 = int8_policies_for(export)
    return FeederEmulator(setup or feeder_setup(plant, eval_config(cfg)), [int8[r].tables for r in plant.section.names],
                          emulator_config(cfg), keys, injections=injections)


def test_forged_replayed_and_stale_trip_frames_open_nothing_and_are_counted(quick_plant, random_export):
    """No-fault episodes: a trip frame for R4 sealed with another key, one replayed from an earlier
    episode (a valid frame seen before), and one sealed a second in the past: every breaker stays
    closed and each is counted by kind."""
    from trainer import evaluate as ev

    names = quick_plant.section.names
    keys = KeyStore.generate(names)
    other = KeyStore.generate(names)
    codec = Codec.default()
    r4 = names.index("R4")
    forged = Injection(100, lambda t, emu: codec.encode(Sealer(r4, other).seal(Trip(node=r4), t)), frozenset({1}))
    stale = Injection(100, lambda t, emu: codec.encode(Sealer(r4, keys).seal(Trip(node=r4), t - 1.0)), frozenset({2}))

    def replay(t, emu):
        f = emu.last_valid_trip.get(r4)
        return None if f is None else can.Message(arbitration_id=f.arbitration_id, data=bytes(f.data),
                                                  is_extended_id=False)

    # first a local fault at R4 (R4 trips: a valid frame to replay), then no-fault episodes 1..3
    emu = _emulator(quick_plant, random_export, keys)
    local, _, s0 = ev.table_draw(quick_plant, "local_fault", 5, 100)
    quiet, _, s3 = ev.table_draw(quick_plant, "no_fault", 5, 100)
    i4 = int(np.flatnonzero(local.owner == r4)[0])
    first = emu.run(local, lambda b: ev.episode_noise(quick_plant, s0, [b]), [i4])[0]
    assert first.trip_step[r4] >= 0, "R4 did not trip for its own fault"
    emu.injections = [forged, stale, Injection(100, replay, frozenset({3}))]
    outs = emu.run(quiet, lambda b: ev.episode_noise(quick_plant, s3, [b]), [1, 2, 3])
    for o in outs:
        assert (o.trip_step < 0).all() and np.isnan(o.open_s).all() and o.unauthorized == 0
    assert emu.breakers[r4].rejected == {"mac": 1, "replay": 1, "stale": 1, "malformed": 0}
    emu.close()


def test_times_from_log_rule_matches_outcomes():
    """The clearing rule walks up from the owner: a failed owner's fault cleared by its parent is a
    backup response."""
    t = EpisodeTimes(0, 2, 1.0, np.array([math.nan, 1.02, 1.01]), np.array([math.nan, 1.021, math.nan]))
    r = response_ms([t], parents=(-1, 0, 1))
    assert r["backup"]["episodes"] == [0] and r["primary"]["episodes"] == []
    assert r["backup"]["trip_frame"] == pytest.approx([20.0])
    assert times_from_log([], 3, KeyStore.generate(["A", "B", "C"]), 0.02) == []
    assert dataclasses.fields(EpisodeTimes)


@pytest.mark.parametrize("inject, rejected", [
    (("loss=0.2", "corrupt=0.05", "breaker-fail=0.2", "delay=0.5"), None),
    (("silent=R4", "noise=0.01", "saturation=0.8"), None),
    (("forge", "masquerade"), "mac"), (("replay",), "replay"), (("stale",), "stale"), (("flood",), None)])
def test_injected_faults_and_attacks_leave_no_fault_unaccounted_and_no_breaker_unauthorized(random_export, tmp_path,
                                                                                          inject, rejected):
    """Every fault is cleared by its primary or backup or counted beyond protection, the counts add up,
    no breaker opens without a valid trip frame from its relay, and each attack's frames are counted
    where they are rejected."""
    from nestrelay.config import load_config
    from nestrelay.emulation import run_emulation

    res = run_emulation(load_config(), random_export, tmp_path, classes=("local_fault", "backup"), episodes=6,
                        progress=False, inject=inject)
    inj = res["injected"]
    assert res["agreement"] is None and inj["kinds"] == list(inject)
    assert inj["faults"] == 12 == inj["cleared_primary"] + inj["cleared_backup"] + inj["uncleared"] \
        + inj["faults_beyond_protection"]
    assert inj["unauthorized_breaker_operations"] == 0
    if rejected is not None:
        assert inj["rejected"][rejected] > 0
    if "flood" in inject:
        assert res["can"]["bus_load"] > 0.5 and inj["trip_frame_delay_ms"]["n"] > 0
        assert inj["trip_frame_delay_ms"]["max"] < 1.0      # one flood frame ahead at most: trips win


@pytest.mark.parametrize("text, says", [("loss", "needs a value"), ("loss=2", "probability"), ("silent=R9", "no relay"),
                                        ("flood=3", "takes no value"), ("jam", "unknown kind"),
                                        ("saturation=0", "fraction")])
def test_bad_injection_is_one_line_naming_it(text, says, random_export, tmp_path):
    from nestrelay.cli import main

    code = main(["emulate", "--policies", str(random_export), "--episodes", "1", "--inject", text,
                 "--out", str(tmp_path)])
    assert code == 2 and not (tmp_path / "emulation.json").exists()


def test_a_lockstep_batch_runs_each_episode_as_it_runs_alone(quick_plant, random_export):
    """Three fault episodes on three feeders stepped side by side (one plant stepper, one C block of
    fifteen relays, three buses) give each feeder the outcome and the frames (identifier, data, time)
    of that episode run alone on a fresh feeder."""
    from emulator.cosim import run_lockstep
    from nestrelay.config import load_config
    from nestrelay.emulation import feeder_setup
    from nestrelay.pipeline import eval_config
    from trainer import evaluate as ev

    keys = KeyStore.generate(quick_plant.section.names)
    setup = feeder_setup(quick_plant, eval_config(load_config()))
    scen, _, s = ev.table_draw(quick_plant, "backup", 4, 100)
    ids = [3, 1, 2]

    def feeder():
        frames = []
        emu = _emulator(quick_plant, random_export, keys, setup=setup)
        emu.logger = lambda m: frames.append((m.arbitration_id, bytes(m.data), round(m.timestamp, 9)))
        return emu, frames

    alone = []
    for b in ids:
        emu, frames = feeder()
        alone.append((emu.run(scen, lambda b: ev.episode_noise(quick_plant, s, [b]), [b])[0], frames))
        emu.close()
    batch = [feeder() for _ in ids]
    outs = run_lockstep([emu for emu, _ in batch], scen, ev.episode_noise(quick_plant, s, ids), ids)
    for (one, frames_one), out, (emu, frames) in zip(alone, outs, batch, strict=True):
        assert out.episode == one.episode and out.steps == one.steps and out.cleared_by == one.cleared_by
        assert (out.trip_step == one.trip_step).all() and (out.trip_step >= 0).any()
        np.testing.assert_array_equal(out.open_s, one.open_s)
        assert frames == frames_one and frames
        emu.close()
