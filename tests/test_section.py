"""Relay section derivation: IEEE 34 (the seed's Fig. 2) and a small feeder with other branching."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from emulator.plant.section import Zone, derive_section
from emulator.plant.types import Branch, FaultBatch, FaultPoint, Line, PlantError

REF = Path("/work/shared/reference/ieee34")
IEEE34_RELAYS = {"R1": "L19", "R2": "L30", "R3": "L17", "R4": "L20", "R5": "L31"}


def _rows(path: Path):
    with open(path) as f:
        yield from csv.DictReader(line for line in f if not line.startswith("#"))


def ieee34_lines() -> dict[str, Line]:
    """The 32 line segments of the reference data, in file order."""
    return {r["name"]: Line(r["name"], r["from_bus"], r["to_bus"], tuple(int(c) for c in r["phases"]),
                            float(r["length_kft"])) for r in _rows(REF / "lines.csv")}


def ieee34_branches() -> list[Branch]:
    """Lines + substation transformer, XFM1 and the two regulators (reference data)."""
    out = [Branch(ln.name, ln.bus1, ln.bus2, ln.phases) for ln in ieee34_lines().values()]
    for r in _rows(REF / "devices.csv"):
        if r["kind"] in ("transformer", "regulator"):
            out.append(Branch(r["name"], r["bus1"], r["bus2"], tuple(int(c) for c in r["phases"])))
    return out


def ieee34_bus_phases() -> dict[str, tuple[int, ...]]:
    ph: dict[str, set[int]] = {}
    for br in ieee34_branches():
        for b in (br.bus1, br.bus2):
            ph.setdefault(b, set()).update(br.phases)
    return {b: tuple(sorted(p)) for b, p in ph.items()}


@pytest.fixture(scope="module")
def sec34():
    return derive_section(ieee34_branches(), "sourcebus", IEEE34_RELAYS, ieee34_bus_phases())


def test_ieee34_relays(sec34):
    r = sec34.relays
    assert sec34.names == ["R1", "R2", "R3", "R4", "R5"]
    assert {n: (x.line, x.bus) for n, x in r.items()} == {
        "R1": ("L19", "836"), "R2": ("L30", "860"), "R3": ("L17", "834"), "R4": ("L20", "836"),
        "R5": ("L31", "862")}
    assert r["R5"].phases == (2,)
    assert r["R3"].phases == (1, 2, 3)


def test_ieee34_zones(sec34):
    r = sec34.relays
    assert r["R3"].zone_buses == {"860"} and r["R3"].zone_lines == {"L17"}
    assert r["R2"].zone_buses == {"836"} and r["R2"].zone_lines == {"L30"}
    assert r["R1"].zone_buses == {"840"} and r["R1"].zone_lines == {"L19"}
    assert r["R4"].zone_buses == {"862"} and r["R4"].zone_lines == {"L20"}
    assert r["R5"].zone_buses == {"838"} and r["R5"].zone_lines == {"L31"}
    assert sec34.owner(FaultPoint(bus="862")) == "R4"
    assert sec34.owner(FaultPoint(bus="836")) == "R2"
    assert sec34.owner(FaultPoint(bus="834")) is None
    assert sec34.owner(FaultPoint(bus="848")) is None
    assert sec34.owner(FaultPoint(line="XFM1", fraction=0.5)) is None
    assert sec34.owner(FaultPoint(line="L31", fraction=0.3)) == "R5"
    assert sec34.zone("R4", FaultPoint(bus="862")) is Zone.MAIN
    assert sec34.zone("R4", FaultPoint(bus="838")) is Zone.BACKUP
    assert sec34.zone("R2", FaultPoint(line="L20", fraction=0.5)) is Zone.BACKUP
    assert sec34.zone("R2", FaultPoint(bus="840")) is Zone.BACKUP
    assert sec34.zone("R2", FaultPoint(bus="838")) is Zone.OUTSIDE     # grandchild's zone
    assert sec34.zone("R3", FaultPoint(bus="836")) is Zone.BACKUP
    assert sec34.zone("R5", FaultPoint(bus="862")) is Zone.OUTSIDE     # upstream of R5
    assert sec34.backup_buses("R2") == {"840", "862"}
    assert sec34.backup_lines("R5") == frozenset()


def test_ieee34_tree_and_order(sec34):
    r = sec34.relays
    assert {n: x.parent for n, x in r.items()} == {"R1": "R2", "R2": "R3", "R3": None, "R4": "R2",
                                                   "R5": "R4"}
    assert r["R2"].children == ("R1", "R4") and r["R4"].children == ("R5",) and r["R5"].children == ()
    assert {n: x.height for n, x in r.items()} == {"R1": 0, "R5": 0, "R4": 1, "R2": 2, "R3": 3}
    assert {n: sec34.descendants(n) for n in r} == {"R1": [], "R2": ["R1", "R4", "R5"],
                                                    "R3": ["R1", "R2", "R4", "R5"], "R4": ["R5"], "R5": []}
    assert sec34.groups == [["R1", "R5"], ["R4"], ["R2"], ["R3"]]
    assert sec34.order == ["R1", "R5", "R4", "R2", "R3"]


def test_ieee34_relay_line_reversed_still_oriented():
    br = [Branch(b.name, b.bus2, b.bus1, b.phases) if b.name in ("L30", "L31") else b
          for b in ieee34_branches()]
    sec = derive_section(br, "sourcebus", IEEE34_RELAYS)
    assert sec.relays["R2"].bus == "860" and sec.relays["R5"].bus == "862"
    assert sec.order == ["R1", "R5", "R4", "R2", "R3"]


def test_owner_index_vectorised(sec34):
    buses = sorted(ieee34_bus_phases())
    lines = list(ieee34_lines())
    pts = [("bus", "862"), ("bus", "834"), ("line", "L31"), ("line", "L17"), ("none", None),
           ("bus", "840"), ("line", "L1")]
    kind = np.array([{"bus": 1, "line": 2, "none": 0}[k] for k, _ in pts])
    where = np.array([buses.index(n) if k == "bus" else lines.index(n) if k == "line" else 0
                      for k, n in pts])
    fb = FaultBatch(kind, where, np.full(len(pts), 0.5), np.ones(len(pts)), np.zeros(len(pts)))
    got = sec34.owner_index(fb, buses, lines)
    names = sec34.names
    want = [names.index("R4"), -1, names.index("R5"), names.index("R3"), -1, names.index("R1"), -1]
    assert got.tolist() == want
    z = sec34.zone_codes("R4", got)
    assert z.tolist() == [Zone.MAIN, 0, Zone.BACKUP, 0, 0, 0, 0]


# A second feeder: S -a- 1 -b- 2; bus 2 branches to three relays (T1, T2, T3); T2 leads a deeper
# chain T2 -> U1 -> V1 through a transformer; T3 has an unprotected lateral; a relay on a lateral
# off the unprotected part (W1) has no parent in the section other than the top relay.
#
#   S --a-- 1 --b[TOP]-- 2 --c[T1]-- 3 --d-- 4
#                        |-- e[T2]-- 5 --X1(xf)-- 6 --f[U1]-- 7 --g-- 8 --h[V1]-- 9
#                        |-- i[T3]-- 10 --j-- 11 --k-- 12
#                                          \--m[W1]-- 13
#   and 1 --n-- 14 (upstream of TOP: no zone)
def small_feeder():
    br = [Branch("a", "S", "1", (1, 2, 3)), Branch("b", "1", "2", (1, 2, 3)),
          Branch("c", "2", "3", (1, 2, 3)), Branch("d", "3", "4", (1,)),
          Branch("e", "5", "2", (1, 2, 3)), Branch("X1", "5", "6", (1, 2, 3)),
          Branch("f", "6", "7", (1, 2, 3)), Branch("g", "7", "8", (1, 2, 3)),
          Branch("h", "8", "9", (3,)), Branch("i", "2", "10", (1, 2, 3)),
          Branch("j", "10", "11", (1, 2)), Branch("k", "11", "12", (2,)),
          Branch("m", "11", "13", (1,)), Branch("n", "1", "14", (2,))]
    relays = {"TOP": "b", "T1": "c", "T2": "e", "T3": "i", "U1": "f", "V1": "h", "W1": "m"}
    return br, relays


def test_small_feeder_section():
    br, relays = small_feeder()
    sec = derive_section(br, "S", relays)
    r = sec.relays
    assert r["T2"].bus == "2" and r["U1"].bus == "6" and r["V1"].bus == "8"
    assert r["V1"].phases == (3,)
    assert {n: x.parent for n, x in r.items()} == {"TOP": None, "T1": "TOP", "T2": "TOP", "T3": "TOP",
                                                   "U1": "T2", "V1": "U1", "W1": "T3"}
    assert r["TOP"].children == ("T1", "T2", "T3")
    assert r["TOP"].zone_buses == {"2"} and r["TOP"].zone_lines == {"b"}
    assert r["T1"].zone_buses == {"3", "4"} and r["T1"].zone_lines == {"c", "d"}
    assert r["T2"].zone_buses == {"5", "6"} and r["T2"].zone_lines == {"e", "X1"}
    assert r["U1"].zone_buses == {"7", "8"} and r["U1"].zone_lines == {"f", "g"}
    assert r["V1"].zone_buses == {"9"} and r["V1"].zone_lines == {"h"}
    assert r["T3"].zone_buses == {"10", "11", "12"} and r["T3"].zone_lines == {"i", "j", "k"}
    assert r["W1"].zone_buses == {"13"}
    assert sec.owner(FaultPoint(bus="14")) is None and sec.owner(FaultPoint(bus="1")) is None
    assert sec.owner(FaultPoint(line="X1", fraction=0.5)) == "T2"      # transformer point
    assert sec.zone("TOP", FaultPoint(bus="12")) is Zone.BACKUP
    assert sec.zone("TOP", FaultPoint(bus="7")) is Zone.OUTSIDE
    assert sec.zone("T2", FaultPoint(bus="8")) is Zone.BACKUP
    assert {n: x.height for n, x in r.items()} == {"TOP": 3, "T1": 0, "T2": 2, "T3": 1, "U1": 1,
                                                   "V1": 0, "W1": 0}
    assert sec.groups == [["T1", "V1", "W1"], ["T3", "U1"], ["T2"], ["TOP"]]
    assert sec.order == ["T1", "V1", "W1", "T3", "U1", "T2", "TOP"]
    pos = {n: i for i, n in enumerate(sec.order)}
    for n, x in r.items():       # post-order: every relay after its children
        assert all(pos[c] < pos[n] for c in x.children)
    # zones partition the points below the top relay's line
    owned = [b for b, o in sec.bus_owner.items() if o is not None]
    assert sorted(owned) == sorted(set().union(*(x.zone_buses for x in r.values())))


def test_relay_forest_without_common_parent():
    br, _ = small_feeder()
    sec = derive_section(br, "S", {"A": "c", "B": "n"})
    assert sec.relays["A"].parent is None and sec.relays["B"].parent is None
    assert sec.groups == [["A", "B"]]


@pytest.mark.parametrize("mutate, msg", [
    (lambda br, rl: (br, {**rl, "Z": "nope"}), "unknown line 'nope'"),
    (lambda br, rl: (br + [Branch("loop", "4", "12", (1,))], rl), "not radial"),
    (lambda br, rl: (br + [Branch("par", "3", "4", (1,))], rl), "not radial"),
    (lambda br, rl: (br + [Branch("iso", "50", "51", (1,))], rl), "disconnected"),
    (lambda br, rl: (br + [Branch("a", "4", "52", (1,))], rl), "duplicate branch"),
    (lambda br, rl: (br, {**rl, "Z": "c"}), "both on line c"),
    (lambda br, rl: (br, {}), "no relay lines"),
])
def test_bad_topology(mutate, msg):
    br, relays = mutate(*small_feeder())
    with pytest.raises(PlantError, match=msg):
        derive_section(br, "S", relays)


def test_bad_source_and_phases():
    br, relays = small_feeder()
    with pytest.raises(PlantError, match="source bus"):
        derive_section(br, "nowhere", relays)
    with pytest.raises(PlantError, match="line h phases"):
        derive_section(br, "S", relays, {"8": (1, 2), "9": (3,)})
    sec = derive_section(br, "S", relays)
    with pytest.raises(PlantError, match="unknown bus"):
        sec.owner(FaultPoint(bus="99"))
    with pytest.raises(PlantError, match="unknown relay"):
        sec.zone("nobody", FaultPoint(bus="1"))
