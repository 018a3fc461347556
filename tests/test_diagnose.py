"""`nestrelay diagnose`: learners against their teacher on one relay's cases, one episode traced."""

import json
import subprocess
import sys

import numpy as np
import pytest


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "nestrelay.cli", "diagnose", *args], capture_output=True, text=True)


def _before(trips, hi: int) -> list[int]:
    """Trip steps as a trace to sample ``hi`` sees them (a later trip: -1, none)."""
    return [t if t < hi else -1 for t in trips]


def test_versus_counts_both_and_the_trace_reproduces_a_listed_episode(untrained_r5, tmp_path):
    r = run_cli("--policies", str(untrained_r5), "--relay", "R5", "--episodes", "12", "--json", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["episodes"] == 12 and out["seed"] == 100 and out["class"] == "local_fault"
    assert json.loads((tmp_path / "diagnose.json").read_text()) == out
    failed = out["failed"]
    assert failed["rl"] >= 10 and failed["teacher"] <= 2, failed   # an untrained R5 against the teacher as every relay
    assert out["only_rl"] == len(out["listed"]) >= 8
    row = out["listed"][0]
    hi = 300
    r = run_cli("--policies", str(untrained_r5), "--relay", "R5", "--episodes", "12", "--json",
                "--trace", str(row["episode"]), "--to", str(hi))
    assert r.returncode == 0, r.stderr
    tr = json.loads(r.stdout)
    assert tr["fault_step"] == row["fault_step"] and [s["n"] for s in tr["samples"]] == list(range(hi))
    assert _before(tr["trip_step"].values(), hi) == _before(row["trip_step"]["rl"], hi)
    r5 = list(tr["trip_step"]).index("R5")
    assert all(s["actions"][r5] == s["action"] for s in tr["samples"])


def test_table_is_table_v_of_the_learned_policies_alone(quick_plant, untrained_r5):
    """--table: trainer.evaluate.failure_rates of rl alone (no export here: no rl_int8) on the
    evaluation's episodes (seed 100 + the config's seed); the untrained R5 fails its local faults."""
    import numpy as np

    from trainer.evaluate import EvalConfig, RLBank, failure_rates
    from trainer.networks import load_checkpoint

    r = run_cli("--policies", str(untrained_r5), "--table", "--episodes", "5", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["seed"] == 100 and list(out["failure_rates"]) == ["local_fault", "backup", "remote_fault", "no_fault"]
    assert set(out["failure_rates"]["local_fault"]) == {"rl"}
    net, norm, _ = load_checkpoint(untrained_r5 / "policy_R5")
    ref = failure_rates(quick_plant, {"rl": RLBank(quick_plant, {"R5": (net, norm)})},
                        EvalConfig(episodes_per_class=5, horizon_cycles=120.0), 100, progress=False)
    assert out["failure_rates"] == json.loads(json.dumps(ref))
    assert np.isclose(out["failure_rates"]["local_fault"]["rl"]["per_relay"]["R5"], 1.0)


def test_table_lists_its_failed_episodes_and_traces_one_of_them(untrained_r5):
    """--table lists each class's failed episodes (the untrained R5's local fault among them, with its
    fault's place), and --table --trace replays a listed episode of Table V's draw: its inception and
    its trips as listed."""
    r = run_cli("--policies", str(untrained_r5), "--table", "--episodes", "5", "--json")
    assert r.returncode == 0, r.stderr
    local = json.loads(r.stdout)["failure_rates"]["local_fault"]["rl"]
    assert len(local["listed"]) == local["failures"] >= 1
    row = next(x for x in local["listed"] if x["relay"] == "R5")
    assert "R5" in row["failures"] and row["fault_at"].split()[0] in ("bus", "line") and row["fault_step"] >= 0
    hi = 300
    r = run_cli("--policies", str(untrained_r5), "--table", "--class", "local_fault", "--episodes", "5", "--json",
                "--trace", str(row["episode"]), "--watch", "R5", "--to", str(hi))
    assert r.returncode == 0, r.stderr
    tr = json.loads(r.stdout)
    assert tr["relay"] is None and tr["fault_step"] == row["fault_step"]
    assert _before(tr["trip_step"].values(), hi) == _before(row["trip_step"], hi)


def test_table_with_baselines_at_another_noise(untrained_r5):
    """--table --baselines --noise-pu: the baselines beside the learned relays, on the same episodes
    with the waveform noise replaced after calibration; more noise, more failures for the threshold."""
    runs = {}
    for noise in ("0.002", "0.05"):
        r = run_cli("--policies", str(untrained_r5), "--table", "--baselines", "--noise-pu", noise, "--episodes", "6",
                    "--json")
        assert r.returncode == 0, r.stderr
        runs[noise] = json.loads(r.stdout)
        assert set(runs[noise]["failure_rates"]["no_fault"]) == {"rl", "threshold", "inverse_time"}
        assert runs[noise]["noise_pu"] == float(noise)
    failed = {n: sum(c["threshold"]["failures"] for c in o["failure_rates"].values()) for n, o in runs.items()}
    assert failed["0.05"] > failed["0.002"], failed


@pytest.mark.parametrize("args, needle", [
    (["--table", "--relay", "R5"], "not both"),
    (["--table", "--trace", "0", "--episodes", "4"], "--watch"),
    (["--table", "--trace", "99", "--episodes", "4", "--watch", "R5"], "episode 99"),
    ([], "--relay"),
    (["--relay", "R9"], "R9"),
    (["--relay", "R5", "--trace", "99", "--episodes", "4"], "episode 99"),
    (["--relay", "R5", "--trace", "0", "--episodes", "4", "--watch", "R7"], "R7"),
    (["--relay", "R5", "--episodes", "0"], "--episodes"),
    (["--relay", "R5", "--noise-pu", "0.01"], "go with --table"),
    (["--table", "--noise-pu", "1.5"], "--noise-pu must be in [0, 1)"),
])
def test_bad_input_is_one_line_and_status_2(untrained_r5, args, needle):
    r = run_cli("--policies", str(untrained_r5), *args)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and needle in r.stderr, r.stderr


class _Recorder:
    """A bank that records one episode's newest phase currents at every decision, batch by batch."""

    def __init__(self, inner, batch: int, row: int, relay: int):
        self.inner, self.batch, self.row, self.relay = inner, batch, row, relay
        self.calls, self.i_pu = -1, []

    def reset(self, B: int) -> None:
        self.calls += 1
        self.inner.reset(B)

    def decide(self, sim):
        if self.calls == self.batch:
            self.i_pu.append(sim.obs[self.row, self.relay, 18:21].copy())
        return self.inner.decide(sim)


def test_trace_replays_the_evaluation_run_of_its_episode(quick_plant):
    """A traced episode in the second batch of the draw runs with its batch's noise seed: its currents,
    sample by sample, and its trips are the evaluation run's. Traced with its own teacher, every action
    is the teacher's."""
    from emulator.plant.scenarios import EvalClass
    from trainer import diagnose
    from trainer.evaluate import CallableBank, EvalConfig, _batched
    from trainer.teacher import teacher_policies

    teachers = teacher_policies(quick_plant)
    bank = CallableBank(quick_plant, teachers)
    cfg = EvalConfig(batch=4)
    scen = diagnose.zone_scenarios(quick_plant, "R4", EvalClass.BACKUP, 10, 100)
    hi, e = 200, 6
    k = quick_plant.section.names.index("R4")
    rec = _Recorder(bank, e // 4, e % 4, k)
    res = _batched(quick_plant, rec, scen, cfg, 100)
    tr = diagnose.trace(quick_plant, bank, teachers["R4"], scen, cfg, 100, e, "R4", 0, hi)
    n = min(hi, len(rec.i_pu))
    assert n > 50
    assert np.allclose([s["i_pu"] for s in tr["samples"][:n]], np.round(rec.i_pu[:n], 3), atol=1e-6)
    assert list(tr["trip_step"].values()) == [t if t < hi else -1 for t in res.record.trip_step[e].tolist()]
    assert all(s["action"] == s["teacher"] for s in tr["samples"])
    assert any(s["action"] for s in tr["samples"])
