"""The HIL run (hil_scripts/hil_run.py): the plant, five relay and five breaker processes on python-can's
udp_multicast inside a network namespace the script makes, paced by the wall clock; one relay's process
killed at the first fault (``--inject silent=R4``)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # hil_scripts: a folder of scripts
from hil_scripts.vm import netns_unavailable_reason  # noqa: E402


def test_multi_process_run_on_udp_multicast_clears_the_faults_with_a_relay_killed(random_export, tmp_path):
    """R4's process is killed at the first fault: every fault is still cleared (R4's by the relay
    upstream) or beyond protection, R4's breaker and the relay upstream of R4 count its missing
    heartbeats and notice it silent, and no listener notices any other relay silent."""
    reason = netns_unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    out = tmp_path / "hil"
    done = subprocess.run([sys.executable, str(REPO / "hil_scripts/hil_run.py"), "--policies", str(random_export),
                           "--bus", "udp_multicast", "--episodes", "4", "--out", str(out), "--inject", "silent=R4"],
                          capture_output=True, text=True, timeout=600, cwd=REPO)
    assert done.returncode == 0, done.stderr[-3000:]
    hil = json.loads((out / "hil.json").read_text())["hil"]
    assert hil["processes"] == 11 and hil["episodes"] == 4 and hil["faults"] == 4
    # cleared or beyond protection; on a loaded machine a late trip frame is stale and the backup clears
    assert hil["cleared_primary"] + hil["cleared_backup"] + hil["faults_beyond_protection"] == 4
    assert hil["trip_frame_latency_ms"]["n"] > 0 and hil["frames_logged"] > 0
    assert set(hil["deadline_misses"]) == {"plant", "relays", "samples"}
    assert hil["silent"]["relay"] == "R4" and hil["silent"]["killed_at_s"] is not None
    of_r4 = {w["listener"]: w for w in hil["heartbeat_watches"] if w["relay"] == "R4"}
    assert "breaker_R4" in of_r4 and len(of_r4) == 2          # its breaker and the relay upstream
    assert all(w["missed"] >= 1 and w["detected"] == 1 for w in of_r4.values())
    assert all(w["detected"] == 0 for w in hil["heartbeat_watches"] if w["relay"] != "R4")
    print(f"\nHIL on udp_multicast, R4 killed: R4's heartbeats missed {[w['missed'] for w in of_r4.values()]}, "
          f"trip frame latency {hil['trip_frame_latency_ms']}, sample lateness "
          f"{hil['sample_lateness_ms']}, deadline misses {hil['deadline_misses']}")
