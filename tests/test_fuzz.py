"""The firmware's libFuzzer targets (firmware/fuzz/): their regression inputs replay clean and a short
run of each from real seeds finds nothing. `make fuzz` runs each for 1,000,000 executions."""

import pytest

from firmware.fuzz import run

# executions per target in the default run: about a minute in all on this machine's two cores
SHORT_RUNS = {"unpack": 100_000, "init": 10_000, "step": 10_000}

_missing = run.missing_toolchain()
pytestmark = pytest.mark.skipif(_missing is not None, reason=f"fuzz targets cannot be built: {_missing}")


@pytest.fixture(scope="module")
def fuzz_env(random_export, tmp_path_factory):
    """The targets built, the tables file and seeds written from the session's untrained export (the
    export `make fuzz` makes): (environment, work folder)."""
    run.build()
    work = tmp_path_factory.mktemp("fuzz")
    return run.write_inputs(run.table_sets(random_export / "export"), work), work


def test_every_frame_of_the_dbc_is_a_target(fuzz_env):
    """unpackers.inc, derived from the generated header at build time, lists one unpacker per frame of
    the DBC, and each has a seed."""
    import cantools

    from emulator.can.codec import DBC_PATH

    _, work = fuzz_env
    messages = cantools.database.load_file(DBC_PATH, strict=True).messages
    listed = (run.BUILD / "unpackers.inc").read_text().splitlines()
    assert sorted(listed) == sorted(f"X({m.name.lower()}, {m.name.upper()})" for m in messages)
    assert len(list((work / "seeds" / "unpack").iterdir())) == len(messages)


@pytest.mark.parametrize("target", run.TARGETS)
def test_regression_inputs_replay_clean(fuzz_env, target):
    env, _ = fuzz_env
    n = run.replay(target, env)
    if target == "init":
        assert n >= 1   # the table set with a tick beyond INT32_MAX


@pytest.mark.parametrize("target", run.TARGETS)
def test_short_fuzz_run_is_clean(fuzz_env, target):
    env, work = fuzz_env
    result = run.fuzz(target, SHORT_RUNS[target], work, env)
    assert result.runs == SHORT_RUNS[target]
    assert result.cov > 0 and result.ft >= result.cov
    print(result.line())


def test_tick_beyond_the_counter_range_is_refused(random_export):
    """fuzz_init's first find: rfw_init accepted a tick the counter machine refuses (> INT32_MAX), so
    every rfw_step of an accepted table set failed."""
    from firmware import rfw

    tables = run.table_sets(random_export / "export")[0]
    with pytest.raises(rfw.FirmwareError, match="RFW_E_PARAM"):
        rfw.Firmware(tables.replace(tick=2**31))
    rfw.Firmware(tables.replace(tick=2**31 - 1))
