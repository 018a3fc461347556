"""report.json against its JSON Schema (docs/report.schema.json): every key present, rates in [0, 1],
and every 95% interval containing its rate."""

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = json.loads((ROOT / "docs" / "report.schema.json").read_text())


def validator(section: str | None = None) -> jsonschema.Draft202012Validator:
    """The report's validator, or one section's (``$defs[section]``: ``nestrelay evaluate``'s
    evaluation.json holds only some of the demo report's sections)."""
    schema = SCHEMA if section is None else {"$defs": SCHEMA["$defs"], "$ref": f"#/$defs/{section}"}
    return jsonschema.Draft202012Validator(schema)


def intervals_not_holding(report: dict) -> list[str]:
    """Where a rate lies outside its interval: every ``{rate, ci}`` object and every robustness point."""
    bad = []

    def walk(node, where):
        if isinstance(node, dict):
            if "rate" in node and "ci" in node and not node["ci"][0] <= node["rate"] <= node["ci"][1]:
                bad.append(where)
            for k, v in node.items():
                walk(v, f"{where}.{k}")

    walk(report, "report")
    for sweep, d in report.get("robustness", {}).items():
        for m, cis in d["ci"].items():
            bad += [f"robustness.{sweep}.{m}[{i}]" for i, (r, (lo, hi)) in enumerate(zip(d[m], cis, strict=True))
                    if not lo <= r <= hi]
    return bad


def test_the_schema_is_valid_and_refuses_what_it_should():
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    row = {"rate": 0.2, "ci": [0.1, 0.3], "n": 10, "per_relay": {"R5": 0.2}}
    good = {c: {m: row for m in ("rl", "threshold", "inverse_time")}
            for c in ("local_fault", "backup", "remote_fault", "no_fault")}
    assert validator("failure_rates").is_valid(good)
    for broken in ({**row, "rate": 1.2}, {**row, "ci": [0.1]}, {k: v for k, v in row.items() if k != "n"}):
        assert not validator("failure_rates").is_valid({**good, "backup": {**good["backup"], "rl": broken}})
    assert not validator("failure_rates").is_valid({k: v for k, v in good.items() if k != "no_fault"})
    assert intervals_not_holding({"failure_rates": good}) == []
    outside = {**good, "backup": {**good["backup"], "rl": {**row, "rate": 0.35}}}
    assert intervals_not_holding({"failure_rates": outside}) == ["report.failure_rates.backup.rl"]


@pytest.mark.slow
def test_a_tiny_demos_report_matches_the_schema(tmp_path):
    """`nestrelay bench plant --quick` and then `nestrelay demo` into one folder, on the quick preset
    cut to a few episodes: report.json has every section (bench included) and passes the schema."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(f'extends = "{ROOT / "configs" / "quick.toml"}"\n'
                   "[nested]\nepisodes_per_relay = 4\nnormalizer_episodes = 8\nselect_every = 0\n"
                   "[calibration]\nnormal_episodes = 40\n"
                   "[evaluation]\nepisodes_per_class = 8\nrobustness_pct = [0, 15]\nsecurity_hours = 0.002\n"
                   "pdf_episodes = 20\n")
    out = tmp_path / "demo"
    for args in (["bench", "plant", "--quick", "--out", str(out)],
                 ["demo", "--config", str(cfg), "--out", str(out), "--no-progress"]):
        r = subprocess.run([sys.executable, "-m", "nestrelay.cli", *args], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
    report = json.loads((out / "report.json").read_text())
    errors = [f"{e.json_path}: {e.message}" for e in validator().iter_errors(report)]
    assert errors == [] and intervals_not_holding(report) == []
    assert report["bench"]["plant"]["ratio"] > 0 and "## Benchmarks" in (out / "report.md").read_text()


def test_a_compare_row_from_a_table_file_enters_the_schema_and_the_table(tmp_path):
    """`evaluate --compare table.json`: another run's learned relays as a row of the results table,
    with that run's config, hash, training seed and episodes; a file without them is refused."""
    from nestrelay.errors import UserError
    from nestrelay.pipeline import compare_row
    from nestrelay.report import markdown

    classes = ["local_fault", "backup", "remote_fault", "no_fault"]
    rates = {c: {"rl": {"rate": 0.4, "ci": [0.3, 0.5], "n": 50, "per_relay": {}}} for c in classes}
    table = tmp_path / "table.json"
    table.write_text(json.dumps({"config": "/x/configs/paper.toml", "config_sha256": "e5c007ba" + "0" * 56,
                                 "seed": 100, "training_seed": 0, "episodes_per_class": 50,
                                 "failure_rates": rates}))
    row = compare_row(str(table), classes)
    assert validator("compare").is_valid([row]) and row["seed"] == 0
    ours = {c: {m: {"rate": 0.0, "ci": [0.0, 0.1], "n": 20, "per_relay": {"R5": 0.0}, "listed": []}
                for m in ("rl", "threshold", "inverse_time")} for c in classes}
    md = markdown({"failure_rates": ours, "compare": [row], "meta": {"config": "q.toml", "seed": 3}})
    assert "| Learned relays of paper.toml (float) | `paper.toml` (e5c007ba) | 0 | 50 | 40.00% [30.00%, 50.00%] |" in md
    assert "| RL (float) | `q.toml` () | 3 | 20 | 0.00% [0.00%, 10.00%] |" in md
    table.write_text(json.dumps({"failure_rates": rates}))
    with pytest.raises(UserError, match="not a Table V file"):
        compare_row(str(table), classes)


def test_the_recorded_paper_learner_is_of_the_current_paper_config_and_enters_the_demos_table(tmp_path):
    """The demo's results table carries the paper's learner as we trained it from docs/results/ (named by
    configs/demo.toml's ``[report] compare``, relative to that file): recorded with the current
    configs/paper.toml (a changed paper.toml fails here until the run is measured again with the
    file's command), and a config naming a missing file gets one error line naming the config."""
    from nestrelay.config import load_config
    from nestrelay.errors import UserError
    from nestrelay.pipeline import compare_rows
    from nestrelay.report import markdown

    classes = ["local_fault", "backup", "remote_fault", "no_fault"]
    (row,) = compare_rows(load_config(ROOT / "configs" / "demo.toml"), [], classes)
    assert row["config_sha256"] == load_config(ROOT / "configs" / "paper.toml").sha256
    assert validator("compare").is_valid([row])
    assert row["command"].startswith("nestrelay train --config configs/paper.toml")
    assert Path(row["file"]).resolve() == ROOT / "docs" / "results" / "paper_seed0.json"
    ours = {c: {"rl": {"rate": 0.0, "ci": [0.0, 0.1], "n": 20, "per_relay": {}, "listed": []}} for c in classes}
    md = markdown({"failure_rates": ours, "compare": [row], "meta": {"config": "demo.toml", "seed": 0}})
    assert f"recorded in `{row['file']}` at commit {row['commit']} by `{row['command']}`" in md
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'extends = "{ROOT / "configs" / "quick.toml"}"\n[report]\ncompare = ["nope.json"]\n')
    with pytest.raises(UserError, match=rf"^{cfg}: \[report\] compare {tmp_path / 'nope.json'}: cannot read"):
        compare_rows(load_config(cfg), [], classes)
