import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nestrelay.config import CONFIG_DIR, load_config
from nestrelay.errors import UserError


def test_shipped_configs_load():
    paper = load_config(CONFIG_DIR / "paper.toml")
    quick = load_config(CONFIG_DIR / "quick.toml")
    assert paper.data["dqn"]["batch_size"] == 32
    assert quick.data["nested"]["episodes_per_relay"] < paper.data["nested"]["episodes_per_relay"]
    assert paper.sha256 != quick.sha256


def test_seed_override():
    assert load_config(seed=7).data["nested"]["seed"] == 7


@pytest.mark.parametrize("text, needle", [
    ("[dqn]\nbatch_size = 'big'\n", "dqn.batch_size"),
    ("[dqn]\nbogus = 1\n", "dqn.bogus"),
    ("[nonsense]\nx = 1\n", "nonsense"),
    ("[dqn\n", "not valid TOML"),
    ("[feeder]\nrelay_lines = { R1 = 3 }\n", "feeder.relay_lines"),
    ("[nested]\nguide_pickup_mult_relay = { R2 = 'low' }\n", "nested.guide_pickup_mult_relay"),
    ("[nested]\nguide_pickup_mult_relay = 1.1\n", "nested.guide_pickup_mult_relay"),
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
    p.write_text("[nested]\nguide_pickup_mult_relay = { R2 = 1.1, R3 = 1 }\n")
    assert load_config(p).section("nested")["guide_pickup_mult_relay"] == {"R2": 1.1, "R3": 1}
    assert load_config().section("nested")["guide_pickup_mult_relay"] == {}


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
        assert set(cfg.data["dqn"]) >= set(load_config(CONFIG_DIR / "paper.toml").data["dqn"])
