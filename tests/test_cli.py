import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "nestrelay.cli", *args], capture_output=True, text=True)


def test_unknown_benchmark_is_one_line_and_status_2():
    r = run_cli("bench", "nonsense")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "nonsense" in r.stderr


def test_unknown_subcommand_is_status_2():
    assert run_cli("frobnicate").returncode == 2


def _one_line_status_2(r, needle):
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and needle in r.stderr, r.stderr


def test_train_bad_config_value(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[dqn]\nlearning_rate = -1.0\n")
    _one_line_status_2(run_cli("train", "--config", str(bad), "--out", str(tmp_path / "o")), "learning_rate")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("text, needle", [
    ('[teacher]\npickup_mult_relay = { R9 = 1.1 }\n', "pickup_mult_relay: unknown relay 'R9'"),
    ('[nested]\nuntrained = "teacher"\n[teacher]\narm = "level"\npickup_mult = 0\n', '"level" needs a pickup'),
    ('[nested]\nphase_rotation = ["R9"]\n', "phase_rotation: unknown relay 'R9'"),
    ('[nested]\nphase_rotation = ["R5"]\n', "phase_rotation: relay 'R5' is not three-phase"),
])
def test_train_config_against_the_section(tmp_path, text, needle):
    """Keys that name relays or need the teacher's pickup are checked against the feeder's section
    before training: one line, status 2, nothing written."""
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    _one_line_status_2(run_cli("train", "--config", str(bad), "--out", str(tmp_path / "o")), needle)
    assert not (tmp_path / "o").exists()


def test_evaluate_writes_table_v_and_the_report(tmp_path, untrained_r5):
    """`nestrelay evaluate` end to end on a small evaluation (configs/quick.toml with fewer episodes,
    two robustness points, a short security run): status 0, the JSON sections on stdout, and in --out
    evaluation.json, evaluation.md (the report of that JSON) and the plots. R5 always holds, so it
    fails every one of its local faults and trips in no episode."""
    import json

    from test_report_schema import intervals_not_holding, validator

    from nestrelay.report import markdown

    cfg = tmp_path / "small.toml"
    cfg.write_text(f'extends = "{ROOT / "configs" / "quick.toml"}"\n[evaluation]\nrobustness_pct = [0, 15]\n'
                   "security_hours = 0.002\npdf_episodes = 20\n")
    out = tmp_path / "ev"
    r = run_cli("evaluate", "--config", str(cfg), "--policies", str(untrained_r5), "--episodes", "12",
                "--no-int8", "--no-progress", "--json", "--out", str(out))
    assert r.returncode == 0, r.stderr
    printed = json.loads(r.stdout)
    assert list(printed) == ["failure_rates", "response_time_ms", "robustness", "security"]
    report = json.loads((out / "evaluation.json").read_text())
    assert {k: report[k] for k in printed} == printed
    assert (out / "evaluation.md").read_text() == markdown(report)
    assert "## Failure rates (the paper's Table V)" in markdown(report)
    assert report["meta"]["horizon_cycles"] == 120 and report["meta"]["episodes_per_class"] == 12
    assert set(report["failure_rates"]["local_fault"]) == {"rl", "threshold", "inverse_time"}
    assert report["failure_rates"]["local_fault"]["rl"]["per_relay"]["R5"] == 1.0
    assert report["response_time_ms"]["rl"]["primary"]["per_relay"].get("R5", {"n": 0})["n"] == 0
    assert report["robustness"]["peak_load"]["increase_pct"] == [0, 15]
    for name in report["plots"]:
        assert (out / name).stat().st_size > 0
    for section in printed:   # the sections the demo's report.json takes from the evaluation
        assert validator(section).is_valid(report[section]), section
    assert intervals_not_holding(report) == []


def test_help_imports_neither_numpy_nor_torch():
    """Building the parser (`nestrelay --help`) stays light: the heavy modules load with a command."""
    code = ("import sys; import nestrelay.cli as c; c.build_parser(); "
            "print(sorted(m for m in ('numpy', 'torch', 'matplotlib') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr


def test_config_prints_each_key_with_its_source(tmp_path):
    import json

    own = tmp_path / "own.toml"
    own.write_text(f'extends = "{ROOT / "configs" / "product.toml"}"\n[dqn]\nbatch_size = 64\n')
    r = run_cli("config", "--config", str(own), "--seed", "3", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    keys = out["keys"]
    assert keys["dqn.batch_size"] == {"value": 64, "from": str(own)}
    assert keys["nested.seed"] == {"value": 3, "from": "--seed"}
    assert keys["agent.tick"]["from"].endswith("configs/product.toml") and keys["agent.tick"]["value"] == 4
    assert keys["dqn.tau"]["from"].endswith("configs/paper.toml") and keys["waveform.adc_bits"]["from"] == "defaults"
    assert out["config_sha256"] and len(keys) > 140
    text = run_cli("config", "--config", str(own)).stdout
    assert any(line.startswith("dqn.batch_size") and line.endswith(f"# {own}") for line in text.splitlines())
    _one_line_status_2(run_cli("config", "--config", str(tmp_path / "none.toml")), "not found")


def test_evaluate_missing_policies_folder(tmp_path):
    _one_line_status_2(run_cli("evaluate", "--policies", str(tmp_path / "nope")), "no such folder")


def test_export_folder_without_policies(tmp_path):
    _one_line_status_2(run_cli("export", "--policies", str(tmp_path)), "no policies")


def test_corrupted_checkpoint_is_refused(tmp_path):
    from trainer.networks import ObsNormalizer, QNetwork, save_checkpoint

    save_checkpoint(tmp_path / "policy_R5", QNetwork(), ObsNormalizer.identity(26), {"relay": "R5"})
    raw = bytearray((tmp_path / "policy_R5.pt").read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (tmp_path / "policy_R5.pt").write_bytes(bytes(raw))
    _one_line_status_2(run_cli("export", "--policies", str(tmp_path)), "policy_R5")


def test_corrupt_int8_onnx_in_an_export_is_refused(tmp_path):
    from nestrelay.errors import UserError
    from nestrelay.export_stage import load_firmware_policies

    (tmp_path / "manifest.json").write_text('{"artifacts": {"policy_R5.int8.onnx": {"sha256": "00"}}, '
                                            '"parity": {"R5": {}}}')
    (tmp_path / "policy_R5.int8.onnx").write_bytes(b"not an onnx model")
    (tmp_path / "summary_R5.json").write_text("{}")
    with pytest.raises(UserError) as exc:
        load_firmware_policies(tmp_path)
    assert "\n" not in str(exc.value) and "policy_R5.int8.onnx" in str(exc.value)


def test_export_of_an_older_table_version_is_refused(tmp_path):
    """An export from before the supervision level (table version 3, no ``tables_version``) is refused
    in one line naming the relay and what to do, before its tables are built."""
    import hashlib
    import json

    from nestrelay.errors import UserError
    from nestrelay.export_stage import load_firmware_policies

    files = {"policy_R5.int8.onnx": b"qdq bytes", "summary_R5.json": b'{"k_ch": [0, 0, 0, 0, 0, 0]}'}
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "manifest.json").write_text(json.dumps({
        "artifacts": {n: {"sha256": hashlib.sha256(d).hexdigest()} for n, d in files.items()},
        "parity": {"R5": {}}}))
    with pytest.raises(UserError, match=r"R5's export has table version 3 or older.*run nestrelay export again"):
        load_firmware_policies(tmp_path)
