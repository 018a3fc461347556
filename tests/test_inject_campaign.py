"""Fault and attack injection campaigns (nestrelay.emulation.run_campaign): one emulator run per
injection on the same fault episodes. Under every fault and attack every fault is cleared by its
primary or its backup or counted beyond protection (every breaker able to clear it stuck), the counts
add up, and no breaker opens without a valid trip frame from its own relay."""

import json
import math
import os
from pathlib import Path

import jsonschema
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
# the checks: the equipment's faults, then the attacks on the bus
CHECKS = ("loss=0.05", "corrupt=0.01", "breaker-fail=0.05", "silent=R4", "noise=0.01", "saturation=0.8", "delay=2",
          "forge", "replay", "stale", "flood", "masquerade")
# episodes per fault class per injection of the slow campaign (the measured campaign in
# emulator/README.md runs 500 per class through the CLI)
CAMPAIGN_EPISODES = int(os.environ.get("NESTRELAY_CAMPAIGN_EPISODES", "20"))
FLOOD_TRIP_WAIT_MAX_MS = 1.0      # a trip frame waits for the frame on the bus and other relays' trips, not the flood
REJECTED_BY = {"forge": "mac", "masquerade": "mac", "replay": "replay", "stale": "stale"}


def check_row(row: dict, faults: int) -> None:
    """The invariants of one injection's counts (``emulator.injected``)."""
    where = row["inject"]
    assert row["faults"] == faults, where
    assert row["faults"] == row["cleared_primary"] + row["cleared_backup"] + row["uncleared"] \
        + row["faults_beyond_protection"], where
    assert row["faults_cleared"] == row["cleared_primary"] + row["cleared_backup"], where
    assert row["uncleared"] == 0 and row["uncleared_episodes"] == [], (where, row["uncleared_episodes"])
    assert row["unauthorized_breaker_operations"] == 0, where
    assert row["clearing_time_ms"]["n"] == row["faults_cleared"], where
    kind = where.partition("=")[0]
    if kind in REJECTED_BY:
        assert row["rejected"][REJECTED_BY[kind]] > 0, where
    else:
        assert row["rejected"] == {"mac": 0, "replay": 0, "stale": 0, "malformed": 0}, where
    if kind == "loss":
        assert row["lost_frames"] > 0
    if kind == "corrupt":
        assert row["corrupted_frames"] > 0
    if kind == "flood":
        assert 0 < row["trip_frame_delay_ms"]["n"] and row["trip_frame_delay_ms"]["max"] < FLOOD_TRIP_WAIT_MAX_MS
    else:
        assert "trip_frame_delay_ms" not in row


def test_a_short_campaign_fills_its_report_table(random_export, tmp_path):
    """Two injections, one episode per fault class: a row each, schema-valid, and the report's table."""
    from nestrelay.config import load_config
    from nestrelay.emulation import run_campaign
    from nestrelay.report import injection_lines

    camp = run_campaign(load_config(), random_export, tmp_path, ("loss=0.05", "forge"), 1, progress=False)
    camp["wall_s"] = 0.0
    schema = json.loads((ROOT / "docs" / "report.schema.json").read_text())
    jsonschema.Draft202012Validator({"$defs": schema["$defs"], "$ref": "#/$defs/injection_campaign"}).validate(camp)
    assert [r["inject"] for r in camp["rows"]] == ["loss=0.05", "forge"]
    for row in camp["rows"]:
        check_row(row, faults=2)
    table = [line for line in injection_lines(camp) if line.startswith("| `")]
    assert len(table) == 2 and table[1].startswith("| `forge` | 2 | 2 |")


def test_a_silent_relay_never_opens_its_breaker_and_its_faults_go_to_backup(random_export, tmp_path, quick_plant):
    from nestrelay.config import load_config
    from nestrelay.emulation import run_emulation

    kept = []
    res = run_emulation(load_config(), random_export, tmp_path, classes=("local_fault", "no_fault"), episodes=8,
                        progress=False, inject=("silent=R4",), keep=kept)
    r4 = quick_plant.section.names.index("R4")
    assert all(math.isnan(o.trip_frame_s[r4]) and math.isnan(o.open_s[r4]) for o in kept)
    own = [o for o in kept if o.owner == r4]
    assert own and all(o.cleared_step >= 0 and o.cleared_by != r4 for o in own)
    # one silence, noticed once by R4's breaker and by the relay upstream: the watches run across the
    # episodes, and the 16 episodes outlast the heartbeat timeout
    assert sum(o.steps for o in kept) / 960 > 3 * 0.25
    inj = res["injected"]
    assert inj["silent_detected"] == {"by_breaker": 1, "by_upstream_relay": 1}
    assert inj["missed_heartbeats"]["by_breaker"] == inj["missed_heartbeats"]["by_upstream_relay"] > 0
    assert np.isfinite([o.open_s[o.cleared_by] for o in own]).all()


@pytest.mark.slow
def test_the_campaign_of_every_fault_and_attack_clears_every_fault_and_opens_nothing_unauthorized(random_export,
                                                                                               tmp_path):
    """CAMPAIGN_EPISODES per fault class (local fault, backup) under each injection of the checks."""
    from nestrelay.config import load_config
    from nestrelay.emulation import CAMPAIGN_CLASSES, run_campaign

    camp = run_campaign(load_config(), random_export, tmp_path, CHECKS, CAMPAIGN_EPISODES, progress=False)
    assert [r["inject"] for r in camp["rows"]] == list(CHECKS)
    for row in camp["rows"]:
        check_row(row, faults=len(CAMPAIGN_CLASSES) * CAMPAIGN_EPISODES)
    flood = next(r for r in camp["rows"] if r["inject"] == "flood")
    print(f"\nflood: trip frames' wait for the bus {flood['trip_frame_delay_ms']} ms")


def test_a_bad_demo_injection_fails_before_training(tmp_path):
    """An entry of ``[emulator] demo_inject`` that is no injection: one line naming the key, exit
    status 2, before anything is trained or written."""
    from nestrelay.cli import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text(f'extends = "{ROOT / "configs" / "quick.toml"}"\n[emulator]\ndemo_inject = ["loss=0.05", "jam"]\n')
    out = tmp_path / "demo"
    assert main(["demo", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 2
    assert not out.exists()


def _outcome(R, owner, trips, cleared_by, stuck=(), fault_step=100, cleared_step=140):
    from emulator.cosim import EpisodeOutcome

    nan = np.full(R, math.nan)
    trip = np.full(R, -1, dtype=np.int64)
    for r, s in trips.items():
        trip[r] = s
    return EpisodeOutcome(episode=0, owner=owner, fault_step=fault_step if owner >= 0 else -1, t0_s=0.0,
                          t_inception_s=0.0, trip_step=trip, backstop=np.zeros(R, dtype=bool), trip_frame_s=nan,
                          open_s=nan.copy(), status_open_s=nan, stuck=np.isin(np.arange(R), stuck),
                          cleared_step=cleared_step if cleared_by >= 0 else -1, cleared_by=cleared_by, steps=200,
                          unauthorized=0)


def test_the_counts_of_a_remote_backup_an_overtrip_and_a_fault_beyond_protection(quick_plant):
    """Hand-made outcomes on the section (R1..R5; R5's fault cleared, in order, by R5, R4, R2, R3):
    R5's fault with R5 and R4 stuck, cleared by R2 (outside R2's zones, but the trip that cleared it: a
    backup clearing, not a spurious trip); R3 tripping after R1's fault was cleared by R1 (spurious);
    R3's fault with R3 stuck (nothing upstream: beyond protection); R2 tripping with no fault."""
    from nestrelay.emulation import _outcome_stats

    R1, R2, R3, R4, R5 = (quick_plant.section.names.index(r) for r in ("R1", "R2", "R3", "R4", "R5"))
    R = 5
    outs = [_outcome(R, R5, {R5: 120, R4: 125, R2: 135}, R2, stuck=(R5, R4)),
            _outcome(R, R1, {R1: 120, R3: 150}, R1),
            _outcome(R, R3, {R3: 120}, -1, stuck=(R3,)),
            _outcome(R, -1, {R2: 50}, -1)]
    c = _outcome_stats(quick_plant, outs)
    assert (c["faults"], c["cleared_primary"], c["cleared_backup"], c["uncleared"], c["faults_beyond_protection"]) \
        == (3, 1, 1, 0, 1)
    assert c["spurious_trips"] == 2 and c["unauthorized_breaker_operations"] == 0
