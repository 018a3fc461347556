import json
import re
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nestrelay.config import CONFIG_DIR, DEFAULTS, MAPPINGS, SCHEMA_FILE, load_config
from nestrelay.errors import UserError

DATA = Path(__file__).resolve().parent / "data"
# keys added after the product and quick presets' policies were trained, each at the value its code
# had hard-coded then (so the presets behave as before)
ADDED = {"calibration": {"normal_episodes": 200, "normal_seed": 5, "normal_samples": 64},
         "teacher": {"flat_counters": [1, 5, 9, 9], "flat_delta_mult": 5.0, "decline_counters": [1, 5, 7, 9],
                     "decline_delta_mult": 3.0},
         "evaluation": {"settle_cycles": 3.0, "batch": 1000, "drift_every_cycles": 30.0, "drift_step": 0.01,
                        "security_segment_s": 20.0},
         "report": {"compare": []},   # the report's rows of other runs
         "nested": {"train_noise_pu": [], "select_start": 0},   # off: the waveform's noise; checks from select_every
         # the emulator's table (it trains nothing)
         "emulator": {"bitrate": 500000, "heartbeat_ms": 250.0, "status_period_ms": 1000.0,
                      "freshness_window_ms": 20.0, "trip_burst": 3, "trip_burst_gap_ms": 1.0, "trip_repeat_ms": 100.0,
                      "heartbeat_timeout": 3, "episode_gap_ms": 10.0, "demo_episodes": 50,
                      "attack_period_ms": 5.0, "demo_inject_episodes": 5,
                      "demo_inject": ["loss=0.05", "corrupt=0.01", "breaker-fail=0.05", "silent=R4", "noise=0.01",
                                      "saturation=0.8", "delay=2", "forge", "replay", "stale", "flood", "masquerade"]}}


# values changed since, on purpose: the plant's fault types (the grounded three-phase fault ABCG
# beside the ungrounded ABC, docs/scenarios.md), the product's early stopping (a new key: its
# training ends a stage once its best validation has stood select_patience episodes) and its
# training noise range (a new key, docs/experiments.md)
CHANGED = {"product.toml": {"scenario.fault_types": ["AG", "BG", "CG", "AB", "BC", "CA", "ABG", "BCG", "CAG", "ABC",
                                                     "ABCG"], "nested.select_patience": 150, "nested.select_start": 150,
                            "nested.train_noise_pu": [0.002, 0.01], "nested.parallel_envs": 32},
           "quick.toml": {"scenario.fault_types": ["AG", "BG", "CG", "AB", "BC", "CA", "ABG", "BCG", "CAG", "ABC",
                                                   "ABCG"], "nested.select_patience": 0,
                          "nested.train_noise_pu": [0.002, 0.01]}}

# keys removed since, each off in both presets and measured worse (docs/experiments.md, "Removed"):
# the recorded configs hold them at these values, so removing them changes no preset's behaviour
REMOVED = {"agent.current_from_zero": False, "agent.current_zero_input": False, "reward.armed_cost": 0.0,
           "dqn.lr_end": 0.0005, "dqn.lr_decay_episodes": 0, "dqn.mistake_share": 0.0, "dqn.mistake_memory": 2000,
           "dqn.weight_ema": 0.0, "nested.select_eval_share": 0.0, "nested.guide_fraction": 0.0,
           "nested.late_start_fraction": 0.0, "nested.late_start_max_samples": 8, "nested.label_reset_lead": False,
           "nested.label_input_view": False, "nested.supervised_training": False}
# keys renamed since (old dotted name -> new), values unchanged: one name for the teacher
RENAMED = {"dqn.expert_weight": "dqn.teacher_weight", "dqn.expert_margin": "dqn.teacher_margin",
           "nested.guide_pickup_mult": "teacher.pickup_mult",
           "nested.guide_pickup_mult_relay": "teacher.pickup_mult_relay",
           "nested.label_pickup_mult_relay": "teacher.learner_pickup_mult_relay", "nested.guide_rel": "teacher.rel",
           "nested.guide_v_hold_pu": "teacher.v_hold_pu", "nested.guide_arm": "teacher.arm",
           "nested.guide_dropout": "teacher.dropout"}
# values renamed since (dotted key -> {old: new})
RENAMED_VALUES = {"nested.untrained": {"graded": "teacher"}}


def _leaves(tree: dict, where: str = "", tables=frozenset(MAPPINGS)) -> dict:
    """``{dotted key: value}``, the per-relay ``tables`` as values."""
    out = {}
    for key, value in tree.items():
        name = f"{where}.{key}" if where else key
        out.update(_leaves(value, name, tables) if isinstance(value, dict) and key not in tables else {name: value})
    return out


def test_shipped_configs_load():
    paper = load_config(CONFIG_DIR / "paper.toml")
    product = load_config(CONFIG_DIR / "product.toml")
    quick = load_config(CONFIG_DIR / "quick.toml")
    assert paper.data["dqn"]["batch_size"] == 32
    assert quick.data["nested"]["episodes_per_relay"] < product.data["nested"]["episodes_per_relay"]
    assert len({paper.sha256, product.sha256, quick.sha256}) == 3


def test_paper_preset_is_the_defaults():
    """configs/paper.toml restates the paper's numbers: its merged config is the schema's defaults, so
    a config that omits a key gets the paper's learner, every feature beyond the paper off."""
    paper = load_config(CONFIG_DIR / "paper.toml")
    with SCHEMA_FILE.open("rb") as f:
        assert paper.data == tomllib.load(f)
    a, d, n = paper.data["agent"], paper.data["dqn"], paper.data["nested"]
    assert (a["tick"], d["buffer_size"], d["teacher_weight"], d["qat"], n["untrained"]) == \
        (1, 10000, 0.0, False, "null")
    assert a["supervision_mult"] == a["reset_interlock_mult"] == a["backstop_rise"] == a["decline_reset_rel"] == 0
    assert a["monotone_countdown_relays"] == [] and paper.data["reward"]["arm_cost"] == 0


@pytest.mark.parametrize("name, recorded", [("product.toml", "product_merged.json"),
                                            ("quick.toml", "quick_merged.json")])
def test_presets_merge_to_the_configs_their_policies_were_trained_with(name, recorded):
    """The product and quick presets, now built on paper.toml and product.toml by ``extends``, merge
    key by key to the configs recorded before (``recorded``), plus the keys added since at the values
    their code had hard-coded and the values changed since on purpose (``CHANGED``)."""
    merged = _leaves(load_config(CONFIG_DIR / name).data)
    old_tables = set(MAPPINGS) | {k.split(".")[-1] for k, v in RENAMED.items() if v.split(".")[-1] in MAPPINGS}
    before = _leaves(json.loads((DATA / recorded).read_text()), tables=old_tables)
    assert {k: before[k] for k in REMOVED} == REMOVED            # each removed key was off in the preset
    before = {RENAMED.get(k, k): RENAMED_VALUES.get(k, {}).get(v, v) if isinstance(v, str) else v
              for k, v in before.items() if k not in REMOVED}
    expected = before | _leaves(ADDED) | CHANGED[name]
    assert sorted(merged) == sorted(expected)
    assert {k: v for k, v in merged.items() if v != expected[k]} == {}


@pytest.mark.parametrize("name, parent", [("product.toml", "paper.toml"), ("quick.toml", "product.toml")])
def test_presets_hold_only_what_they_change(name, parent):
    with (CONFIG_DIR / name).open("rb") as f:
        own = tomllib.load(f)
    assert own.pop("extends") == parent
    base = _leaves(load_config(CONFIG_DIR / parent).data)
    assert {k: v for k, v in _leaves(own).items() if base[k] == v} == {}


def test_mappings_are_the_schemas_inline_tables():
    """The loader's per-relay tables (replaced whole, not merged) are exactly the schema's inline tables."""
    inline = set(re.findall(r"^(\w+)\s*=\s*\{", SCHEMA_FILE.read_text(), flags=re.M))
    assert inline == set(MAPPINGS)


def _mapping_keys():
    with SCHEMA_FILE.open("rb") as f:
        schema = tomllib.load(f)
    return [(section, key) for section, table in schema.items() for key in table if key in MAPPINGS]


@pytest.mark.parametrize("section, key", _mapping_keys())
def test_every_relay_table_is_replaced_whole_and_checked(tmp_path, section, key):
    kind, ref, may_be_empty = MAPPINGS[key]
    good = "L30" if isinstance(ref, str) else 1.2
    p = tmp_path / "one.toml"
    p.write_text(f"[{section}]\n{key} = {{ R2 = {json.dumps(good)} }}\n")
    assert load_config(p).data[section][key] == {"R2": good}
    p.write_text(f"[{section}]\n{key} = {{}}\n")
    if may_be_empty:
        assert load_config(p).data[section][key] == {}
    else:
        with pytest.raises(UserError, match=f"{section}.{key}"):
            load_config(p)
    bad = 3 if isinstance(ref, str) else "'low'"
    for text in (f"{key} = {{ R2 = {bad} }}", f"{key} = {json.dumps(good)}"):
        p.write_text(f"[{section}]\n{text}\n")
        with pytest.raises(UserError, match=f"{section}.{key}") as exc:
            load_config(p)
        assert "\n" not in str(exc.value)


def test_extends_chain_and_provenance(tmp_path):
    (tmp_path / "base.toml").write_text('extends = "%s"\n[dqn]\nbatch_size = 64\n' % (CONFIG_DIR / "product.toml"))
    (tmp_path / "top.toml").write_text('extends = "base.toml"\n[nested]\nseeds = 3\n')
    cfg = load_config(tmp_path / "top.toml", seed=4)
    assert cfg.data["dqn"]["batch_size"] == 64 and cfg.data["nested"]["seeds"] == 3 and cfg.data["agent"]["tick"] == 4
    keys = cfg.provenance()
    assert keys["dqn.batch_size"] == {"value": 64, "from": str(tmp_path / "base.toml")}
    assert keys["nested.seeds"]["from"] == str(tmp_path / "top.toml") and keys["nested.seed"]["from"] == "--seed"
    assert keys["agent.tick"]["from"].endswith("product.toml")
    assert keys["reward.main_trip"]["from"].endswith("paper.toml") and keys["waveform.adc_bits"]["from"] == DEFAULTS
    assert keys["scenario.rf.bands"]["value"] == [[0.1, 100.0], [100.0, 3000.0]]
    assert keys["agent.supervision_mult_relay"]["value"] == {"R3": 1.25}
    assert "extends" not in cfg.data and set(keys) == set(_leaves(cfg.data))


@pytest.mark.parametrize("files, needle", [
    ({"a.toml": 'extends = "b.toml"\n', "b.toml": 'extends = "a.toml"\n'}, "cycle"),
    ({"a.toml": 'extends = "a.toml"\n'}, "cycle"),
    ({"a.toml": 'extends = "gone.toml"\n'}, "gone.toml (extended by"),
    ({"a.toml": "extends = 3\n"}, "'extends' must be a file name"),
    ({"a.toml": 'extends = "b.toml"\n', "b.toml": "[dqn]\nbogus = 1\n"}, "b.toml: unknown config key 'dqn.bogus'"),
])
def test_bad_extends_is_one_clear_error(tmp_path, files, needle):
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    with pytest.raises(UserError) as exc:
        load_config(tmp_path / "a.toml")
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_seed_override():
    assert load_config(seed=7).data["nested"]["seed"] == 7


@pytest.mark.parametrize("text, needle", [
    ("[dqn]\nbatch_size = 'big'\n", "dqn.batch_size"),
    ("[dqn]\nbogus = 1\n", "dqn.bogus"),
    ("[nonsense]\nx = 1\n", "nonsense"),
    ("[dqn\n", "not valid TOML"),
    ("[feeder]\nrelay_lines = { R1 = 3 }\n", "feeder.relay_lines"),
    ("[teacher]\npickup_mult_relay = { R2 = 'low' }\n", "teacher.pickup_mult_relay"),
    ("[teacher]\npickup_mult_relay = 1.1\n", "teacher.pickup_mult_relay"),
    ("[scenario.rf]\nweights = ['a']\n", "scenario.rf.weights"),
])
def test_bad_config_is_one_clear_error(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(UserError) as exc:
        load_config(p)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_relay_tables_are_replaced_whole(tmp_path):
    """A table keyed by relay name is a value, not a section: a config's table replaces the default's."""
    p = tmp_path / "per.toml"
    p.write_text("[teacher]\npickup_mult_relay = { R2 = 1.1, R3 = 1 }\n")
    assert load_config(p).section("teacher")["pickup_mult_relay"] == {"R2": 1.1, "R3": 1}
    assert load_config().section("teacher")["pickup_mult_relay"] == {}


def test_missing_config_file(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_config(tmp_path / "nope.toml")


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.text(min_size=1, max_size=8), st.one_of(st.integers(), st.text(), st.booleans(),
                                                                    st.floats(allow_nan=False)), max_size=4))
def test_arbitrary_dqn_tables_either_load_or_fail_cleanly(tmp_path_factory, table):
    import tomllib  # noqa: F401  (hypothesis data must round-trip through a real TOML file)

    def fmt(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.encode("unicode_escape").decode().replace('"', '\\"') + '"'
        return repr(v) if not isinstance(v, float) or v == v else "nan"

    lines = ["[dqn]"] + [f'"{k.encode("unicode_escape").decode().replace(chr(34), "")}" = {fmt(v)}'
                         for k, v in table.items()]
    p = tmp_path_factory.mktemp("cfg") / "c.toml"
    p.write_text("\n".join(lines) + "\n")
    try:
        cfg = load_config(p)
    except UserError as exc:
        assert "\n" not in str(exc)
    else:
        assert set(cfg.data["dqn"]) == set(load_config(CONFIG_DIR / "paper.toml").data["dqn"])


def test_a_hash_neutral_key_enters_the_hash_only_off_its_neutral_value(tmp_path):
    """Keys added after runs were recorded (``HASH_NEUTRAL``) at their neutral value leave a config's
    hash as it was; set otherwise they change it; the [report] section never enters it."""
    from nestrelay.config import HASH_NEUTRAL

    base = load_config(CONFIG_DIR / "paper.toml")
    assert HASH_NEUTRAL == {"nested.train_noise_pu": [], "nested.select_start": 0}
    neutral = base.with_overrides(nested={"train_noise_pu": []}, report={"compare": ["x.json"]})
    assert neutral.sha256 == base.sha256
    assert base.with_overrides(nested={"train_noise_pu": [0.002, 0.01]}).sha256 != base.sha256
