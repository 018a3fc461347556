"""Feeder import (IEEE 34 from emulator/feeders/ieee34) and bad-input handling of the plant."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from emulator.feeders import FEEDERS_DIR, feeder_path
from emulator.plant.feeder import Feeder
from emulator.plant.solver import PlantSolver
from emulator.plant.types import FaultBatch, FaultPoint, PlantError

RELAYS = {"R1": "L19", "R2": "L30", "R3": "L17", "R4": "L20", "R5": "L31"}


@pytest.fixture(scope="module")
def feeder():
    return Feeder.from_dss("ieee34")


@pytest.fixture(scope="module")
def solver(feeder):
    return PlantSolver(feeder, RELAYS)


def test_feeder_path_resolution(tmp_path):
    master = FEEDERS_DIR / "ieee34" / "Master.dss"
    assert feeder_path("ieee34") == master
    assert feeder_path(FEEDERS_DIR / "ieee34") == master
    assert feeder_path(str(master)) == master
    assert feeder_path(tmp_path) == tmp_path / "Master.dss"


def test_import_contents(feeder):
    assert feeder.n_nodes == 95
    assert len(feeder.lines) == 32 and list(feeder.lines)[:3] == ["L1", "L2", "L3"]
    assert feeder.lines["L31"].bus1 == "862" and feeder.lines["L31"].phases == (2,)
    assert feeder.lines["L28"].phases == (1,)  # 858-864 on phase A (published correction)
    assert feeder.lines["L17"].length_kft == pytest.approx(2.02)
    assert feeder.source_bus == "sourcebus"
    assert feeder.bus("838").phases == (2,) and feeder.bus("890").kv_base == pytest.approx(4.16 / 3 ** 0.5)
    assert len(feeder.loads) == 68
    s890 = next(ld for ld in feeder.loads if ld.name == "S890")
    assert (s890.conn, s890.model, s890.kv, s890.kw, s890.kvar) == ("delta", 5, 4.16, 450.0, 225.0)
    assert all(ld.vminpu == 0.85 and ld.vlowpu == 0.5 for ld in feeder.loads)   # as EPRI's IEEE 34 model
    assert [r.name for r in feeder.regulators] == ["reg1a", "reg1b", "reg1c", "reg2a", "reg2b", "reg2c"]
    assert {t.name for t in feeder.transformers} == {"SubXF", "XFM1"}
    assert len(feeder.capacitors) == 2
    names = {b.name for b in feeder.branches}
    assert {"L17", "SubXF", "XFM1", "reg1a"} <= names
    assert len(feeder.sha256) == 64 and feeder.sha256 == Feeder.from_dss("ieee34").sha256
    for el in feeder.line_elements.values():  # YPrim rows map to real nodes
        assert el.yprim.shape == (len(el.nodes), len(el.nodes)) and np.all(el.nodes >= 0)


def test_regulator_yprim_depends_on_tap(feeder):
    r = feeder.regulators[0]
    assert r.tap_step == pytest.approx(0.00625)
    assert np.abs(r.yprim(0) - r.yprim(10)).max() > 0.1
    with pytest.raises(PlantError, match="tap step"):
        r.yprim(40)


def test_tap_table_and_base_case(feeder, solver):
    assert feeder.taps_for(1.0) == (14, 5, 5, 13, 13, 13)  # README: OpenDSS base case
    assert feeder.tap_grid[0] <= 0.5 and feeder.tap_grid[-1] >= 1.6
    assert np.allclose(np.diff(feeder.tap_grid), 0.01)
    assert feeder.tap_table_s < 5.0
    lo, hi = np.array(feeder.taps_for(0.6)), np.array(feeder.taps_for(1.5))
    assert np.all(hi >= lo)  # more load, more boost
    out = solver.solve(np.ones((1, len(feeder.loads))), [1.0])
    v = np.abs(out.v_nodes[0])

    def pu(bus):
        b = feeder.bus(bus)
        return v[list(b.nodes)] / (b.kv_base * 1000)

    assert pu("814") == pytest.approx([0.946, 0.994, 0.989], abs=0.002)
    assert pu("890") == pytest.approx([0.93, 0.93, 0.93], abs=0.01)


def test_missing_feeder_file(tmp_path):
    with pytest.raises(PlantError) as e:
        Feeder.from_dss(tmp_path / "nothing" / "Master.dss")
    assert "not found" in str(e.value) and "Master.dss" in str(e.value) and "\n" not in str(e.value)


def test_malformed_feeder_file(tmp_path):
    master = tmp_path / "Master.dss"
    master.write_text("Clear\nNew Circuit.x basekv=12.47\nNew Line.a bus1=x bus2=y bogusprop=3\n")
    with pytest.raises(PlantError) as e:
        Feeder.from_dss(master)
    assert str(master) in str(e.value) and "\n" not in str(e.value)
    (tmp_path / "Master.dss").write_text("Redirect missing_lines.dss\n")
    with pytest.raises(PlantError, match="malformed"):
        Feeder.from_dss(tmp_path)


def test_unknown_bus_and_line(solver):
    with pytest.raises(PlantError, match="unknown bus '999'"):
        solver.fault_batch([FaultPoint(bus="999")], ["AG"], [1.0])
    with pytest.raises(PlantError, match="unknown line 'L99'"):
        solver.fault_batch([FaultPoint(line="L99", fraction=0.5)], ["AG"], [1.0])
    with pytest.raises(PlantError, match="R1.s line .L77. is not a line of"):
        PlantSolver(solver.feeder, {"R1": "L77"})


def test_fault_type_not_at_bus(solver):
    with pytest.raises(PlantError, match="AG is not possible at bus 838"):
        solver.fault_batch([FaultPoint(bus="838")], ["AG"], [1.0])
    with pytest.raises(PlantError, match="ABC is not possible on line L31"):
        solver.fault_batch([FaultPoint(line="L31", fraction=0.5)], ["ABC"], [1.0])
    with pytest.raises(PlantError, match="unknown fault type"):
        solver.fault_batch([FaultPoint(bus="838")], ["XG"], [1.0])


def test_negative_rf_and_bad_fraction(solver, feeder):
    with pytest.raises(PlantError, match="fault resistance"):
        solver.fault_batch([FaultPoint(bus="840")], ["AG"], [-1.0])
    with pytest.raises(PlantError, match="fraction"):
        FaultPoint(line="L30", fraction=1.5)
    bad = FaultBatch(np.array([2]), np.array([feeder.line_index("L30")]), np.array([0.0]),
                     np.array([1]), np.array([1.0]))
    with pytest.raises(PlantError, match="fraction along line L30"):
        solver.solve(np.ones((1, len(feeder.loads))), [1.0], bad)
    with pytest.raises(PlantError, match="load_mult"):
        solver.solve(np.ones((1, 3)), [1.0])


def test_import_is_light():
    code = ("import sys, emulator.plant, emulator.plant.feeder, emulator.plant.solver;"
            "bad=[m for m in ('torch','can') if m in sys.modules]; print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def _cli(capsys, *argv):
    from nestrelay.cli import main

    rc = main(["plant", "fault", *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_plant_fault_json(capsys):
    import json

    rc, out, _ = _cli(capsys, "--bus", "838", "--type", "BG", "--rf", "10", "--load-scale", "1.0", "--json")
    assert rc == 0
    relays = json.loads(out)["relays"]
    assert sorted(relays) == ["R1", "R2", "R3", "R4", "R5"]
    assert len(relays["R5"]["i_a"]) == 1 and len(relays["R3"]["v_v"]) == 3
    assert relays["R5"]["i_a"][0] > 100 and relays["R4"]["i_a"][1] > 100
    rc, out, _ = _cli(capsys, "--at-line", "L30", "--fraction", "0.5", "--type", "ABC", "--open", "R4,R5",
                      "--json")
    relays = json.loads(out)["relays"]
    assert rc == 0 and relays["R4"]["i_a"] == [0.0, 0.0, 0.0] and relays["R2"]["i_a"][0] > 100
    rc, out, _ = _cli(capsys, "--type", "none", "--json")
    assert rc == 0 and json.loads(out)["fault"] is None


@pytest.mark.parametrize("argv,needle", [
    (["--bus", "838", "--type", "AG"], "AG is not possible at bus 838"),
    (["--bus", "999", "--type", "AG"], "unknown bus '999'"),
    (["--at-line", "L99", "--fraction", "0.5"], "unknown line 'L99'"),
    (["--bus", "840", "--rf", "-1"], "--rf"),
    (["--at-line", "L30", "--fraction", "1.5"], "fraction"),
    (["--type", "none", "--open", "R9"], "unknown relay 'R9'"),
    (["--type", "none", "--config", "/nonexistent/x.toml"], "config file not found"),
])
def test_cli_plant_bad_input(capsys, argv, needle):
    rc, _, err = _cli(capsys, *argv)
    assert rc == 2 and needle in err and err.count("\n") == 1


def test_cli_bad_config_values(capsys, tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[feeder]\ndss = "ieee34"\nrelay_lines = { R1 = "L77" }\n')
    rc, _, err = _cli(capsys, "--type", "none", "--config", str(cfg))
    assert rc == 2 and "R1's line 'L77' is not a line of" in err
    cfg.write_text('[feeder]\ndss = 5\n')
    rc, _, err = _cli(capsys, "--type", "none", "--config", str(cfg))
    assert rc == 2 and "feeder.dss" in err
    cfg.write_text('[feeder]\ndss = "no_such_feeder"\nrelay_lines = { R1 = "L1" }\n')
    rc, _, err = _cli(capsys, "--type", "none", "--config", str(cfg))
    assert rc == 2 and "feeder file not found" in err
