"""Feeder import through OpenDSSDirect.py.

``Feeder.from_dss(path)`` compiles an OpenDSS feeder and extracts everything the batched phasor solver
needs: the node order (``bus.phase``), buses with phases and kV base, lines, transformers, regulators
(primitive admittance per tap position, read from OpenDSS at each tap), capacitors, the source's Norton
equivalent, loads with their models, and the topology as ``Branch`` records.

Regulator taps come from a table of OpenDSS-solved taps by uniform system load level (``tap_grid``,
``tap_table``): at each grid point OpenDSS solves the feeder with its RegControls active, starting from
neutral taps, and the final taps are stored. ``taps_for(load_scale)`` returns the taps of the nearest grid
point; the taps are then held for the whole episode. The OpenDSS reference used in validation
(``emulator.plant.opendss_ref``) fixes the same taps with the controls off, so both sides solve the same
network. The issue allows this table in place of running the regulator controls per episode.
"""

from __future__ import annotations

import hashlib
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from emulator.plant.types import Branch, Line, PlantError

GROUND = -1  # node index of the ground reference in element node arrays

# OpenDSS length units code -> kft (0 none, 1 mi, 2 kft, 3 km, 4 m, 5 ft, 6 in, 7 cm, 8 mm)
_TO_KFT = {0: 1.0, 1: 5.28, 2: 1.0, 3: 3.2808399, 4: 0.0032808399, 5: 0.001, 6: 1 / 12000.0,
           7: 3.2808399e-5, 8: 3.2808399e-6}

_NEW_RE = re.compile(r"^\s*new\s+(?:object\s*=\s*)?(line|load|transformer|capacitor)\.([^\s!]+)",
                     re.IGNORECASE | re.MULTILINE)


@dataclass(frozen=True)
class Bus:
    name: str
    phases: tuple[int, ...]      # node numbers present (1..3 for phases)
    kv_base: float               # line-to-neutral kV base
    nodes: tuple[int, ...]       # node indices, same order as ``phases``


@dataclass
class Element:
    """An element with its YPrim; ``nodes[i]`` is the node of YPrim row i (-1 ground)."""

    name: str
    kind: str                    # line, transformer, regulator, capacitor, source
    buses: tuple[str, ...]
    nodes: np.ndarray
    yprim: np.ndarray


@dataclass
class Regulator:
    """A single-phase (or n-phase) regulating transformer with its YPrim at every tap position."""

    name: str                    # transformer name as OpenDSS reports it
    control: str                 # RegControl name
    winding: int
    tap_step: float              # per unit per step
    min_step: int
    max_step: int
    buses: tuple[str, ...]
    nodes: np.ndarray
    yprim_by_step: dict[int, np.ndarray]

    def yprim(self, step: int) -> np.ndarray:
        try:
            return self.yprim_by_step[int(step)]
        except KeyError:
            raise PlantError(f"regulator {self.name}: tap step {step} outside "
                             f"[{self.min_step}, {self.max_step}]") from None


@dataclass(frozen=True)
class LoadSpec:
    name: str
    bus: str
    phases: tuple[int, ...]      # bus node numbers of the load's conductors (without the neutral)
    conn: str                    # wye or delta
    model: int                   # OpenDSS load model (1 PQ, 2 Z, 5 |I|; others treated by OpenDSS rules)
    kv: float
    kw: float
    kvar: float
    nphases: int
    vminpu: float
    vmaxpu: float
    vlowpu: float
    nodes: tuple[int, ...]       # node indices of the conductors (neutral last for wye; -1 if grounded)

    @property
    def vbase(self) -> float:
        """Volts across each load phase at nominal, as OpenDSS computes VBase."""
        if self.conn == "delta":
            return self.kv * 1000.0
        return self.kv * 1000.0 / math.sqrt(3.0) if self.nphases in (2, 3) else self.kv * 1000.0

    def phase_branches(self) -> list[tuple[int, int]]:
        """(node a, node b) of each load phase: current flows a -> b through the load."""
        n, c = self.nphases, list(self.nodes)
        if self.conn == "wye":
            return [(c[i], c[-1]) for i in range(n)]
        nconds = len(c)
        return [(c[i], c[(i + 1) % nconds]) for i in range(n)]


@dataclass
class Source:
    name: str
    bus: str
    nodes: np.ndarray            # bus1 node indices (3)
    yprim: np.ndarray            # full YPrim of the source element
    element_nodes: np.ndarray    # node index per YPrim row (-1 ground)
    emf: np.ndarray              # internal EMF per phase (V)
    i_norton: np.ndarray         # Norton injection into ``nodes`` (A)


@dataclass
class Feeder:
    path: Path
    sha256: str
    nodes: list[str]
    node_index: dict[str, int]
    buses: list[Bus]
    bus_index: dict[str, int]
    lines: dict[str, Line]
    line_elements: dict[str, Element]
    transformers: list[Element]
    regulators: list[Regulator]
    capacitors: list[Element]
    source: Source
    source_bus: str
    loads: list[LoadSpec]
    branches: list[Branch]
    tap_grid: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tap_table: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=int))
    import_s: float = 0.0
    tap_table_s: float = 0.0

    # ---- lookups -------------------------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def line_names(self) -> list[str]:
        return list(self.lines)

    @property
    def bus_names(self) -> list[str]:
        return [b.name for b in self.buses]

    def bus(self, name: str) -> Bus:
        i = self.bus_index.get(str(name).strip().lower())
        if i is None:
            raise PlantError(f"unknown bus {name!r}")
        return self.buses[i]

    def line(self, name: str) -> Line:
        key = self._line_keys.get(str(name).strip().lower())
        if key is None:
            raise PlantError(f"unknown line {name!r}")
        return self.lines[key]

    def line_index(self, name: str) -> int:
        return self.line_names.index(self.line(name).name)

    @property
    def _line_keys(self) -> dict[str, str]:
        return {k.lower(): k for k in self.lines}

    # ---- regulator taps ------------------------------------------------------------------------
    def tap_index(self, load_scale) -> np.ndarray:
        """Index of the nearest tap-table grid point for each load scale (clipped to the grid)."""
        s = np.asarray(load_scale, dtype=float)
        g = self.tap_grid
        if len(g) == 0:
            return np.zeros(s.shape, dtype=int)
        step = (g[-1] - g[0]) / max(len(g) - 1, 1)
        return np.clip(np.rint((s - g[0]) / step), 0, len(g) - 1).astype(int)

    def taps_for(self, load_scale: float) -> tuple[int, ...]:
        """Regulator tap steps (one per regulator unit, ``self.regulators`` order) at this load level.

        Taken from the table of OpenDSS-solved taps (nearest grid point); see the module docstring.
        """
        if not self.regulators:
            return ()
        return tuple(int(t) for t in self.tap_table[int(self.tap_index(load_scale))])

    # ---- construction --------------------------------------------------------------------------
    @classmethod
    def from_dss(cls, path: str | Path, tap_grid=None) -> Feeder:
        """Compile ``path`` (a Master.dss, a feeder folder or a folder name under emulator/feeders)."""
        from emulator.feeders import feeder_path

        t0 = time.perf_counter()
        master = feeder_path(path).resolve()
        if not master.is_file():
            raise PlantError(f"feeder file not found: {master}")
        digest, names = _hash_and_names(master)
        dss = compile_dss(master)
        feeder = _extract(dss, master, digest, names)
        t1 = time.perf_counter()
        grid = np.round(np.arange(0.40, 1.7001, 0.01), 4) if tap_grid is None else np.asarray(tap_grid)
        feeder.tap_grid = grid
        feeder.tap_table = solve_tap_table(dss, feeder, grid)
        feeder.tap_table_s = time.perf_counter() - t1
        feeder.import_s = time.perf_counter() - t0
        return feeder


def _hash_and_names(master: Path) -> tuple[str, dict[str, str]]:
    """sha256 over the feeder folder's .dss files (sorted by name) and the declared element names."""
    h = hashlib.sha256()
    names: dict[str, str] = {}
    files = sorted(master.parent.glob("*.dss"))
    if master not in files:
        files.append(master)
    for f in files:
        try:
            data = f.read_bytes()
        except OSError as exc:
            raise PlantError(f"cannot read feeder file {f}: {exc.strerror}") from None
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError:
            text = None
        if text is None or "\0" in text:     # OpenDSS would stop at the first NUL and say little
            raise PlantError(f"malformed feeder file {f}: not text (OpenDSS scripts are plain text)")
        h.update(f.name.encode() + b"\0" + data + b"\0")
        for m in _NEW_RE.finditer(text):
            names[f"{m.group(1).lower()}.{m.group(2).lower()}"] = m.group(2)
    return h.hexdigest(), names


def compile_dss(master: Path):
    """Compile a feeder in the process's OpenDSS engine; errors become one-line PlantErrors."""
    from opendssdirect import dss

    try:
        dss.Text.Command("Clear")
        dss.Text.Command(f'Redirect "{master}"')
    except Exception as exc:  # DSSException: unknown property, missing redirect, bad value ...
        msg = " ".join(str(exc).split())
        raise PlantError(f"malformed feeder file {master}: {msg}") from None
    if dss.Circuit.NumBuses() == 0 or not dss.Vsources.AllNames() or dss.Vsources.AllNames() == ["none"]:
        raise PlantError(f"malformed feeder file {master}: no circuit or source defined")
    return dss


def _yprim(dss) -> np.ndarray:
    y = np.asarray(dss.CktElement.YPrim(), dtype=float)
    n = int(round(math.sqrt(len(y) // 2)))
    return (y[0::2] + 1j * y[1::2]).reshape(n, n)


def _element_nodes(dss, node_index: dict[str, int]) -> tuple[tuple[str, ...], np.ndarray]:
    buses = [b.split(".")[0].lower() for b in dss.CktElement.BusNames()]
    order = dss.CktElement.NodeOrder()
    nconds = dss.CktElement.NumConductors()
    nodes = []
    for i, n in enumerate(order):
        bus = buses[i // nconds]
        nodes.append(GROUND if n == 0 else node_index[f"{bus}.{n}"])
    return tuple(buses), np.asarray(nodes, dtype=int)


def _extract(dss, master: Path, digest: str, names: dict[str, str]) -> Feeder:
    def orig(kind: str, name: str) -> str:
        return names.get(f"{kind}.{name.lower()}", name)

    try:
        dss.Text.Command("Set controlmode=off")
        dss.Solution.Solve()
    except Exception as exc:
        raise PlantError(f"malformed feeder file {master}: {' '.join(str(exc).split())}") from None

    nodes = [n.lower() for n in dss.Circuit.AllNodeNames()]
    node_index = {n: i for i, n in enumerate(nodes)}
    buses = []
    for name in dss.Circuit.AllBusNames():
        dss.Circuit.SetActiveBus(name)
        ph = tuple(int(p) for p in dss.Bus.Nodes())
        buses.append(Bus(name.lower(), ph, float(dss.Bus.kVBase()),
                         tuple(node_index[f"{name.lower()}.{p}"] for p in ph)))
    bus_index = {b.name: i for i, b in enumerate(buses)}

    lines: dict[str, Line] = {}
    line_elements: dict[str, Element] = {}
    branches: list[Branch] = []
    for name in dss.Lines.AllNames():
        if name == "none":
            break
        dss.Circuit.SetActiveElement(f"Line.{name}")
        if not dss.CktElement.Enabled():
            continue
        b, nd = _element_nodes(dss, node_index)
        ph = tuple(int(p) for p in dss.CktElement.NodeOrder()[: dss.CktElement.NumConductors()])
        dss.Lines.Name(name)
        units = dss.Lines.Units()
        length = dss.Lines.Length()
        length_kft = length * _TO_KFT.get(units, 1.0)
        key = orig("line", name)
        lines[key] = Line(key, b[0], b[1], ph, float(length_kft))
        line_elements[key] = Element(key, "line", b, nd, _yprim(dss))
        branches.append(Branch(key, b[0], b[1], ph))

    # regulators: transformers named by a RegControl
    reg_of: dict[str, tuple[str, int]] = {}
    for rc in dss.RegControls.AllNames():
        if rc == "none":
            break
        dss.RegControls.Name(rc)
        reg_of[dss.RegControls.Transformer().lower()] = (rc, int(dss.RegControls.Winding()))

    transformers: list[Element] = []
    regulators: list[Regulator] = []
    for name in dss.Transformers.AllNames():
        if name == "none":
            break
        dss.Circuit.SetActiveElement(f"Transformer.{name}")
        if not dss.CktElement.Enabled():
            continue
        b, nd = _element_nodes(dss, node_index)
        ph = tuple(int(p) for p in dss.CktElement.NodeOrder()[: dss.CktElement.NumPhases()])
        key = orig("transformer", name)
        branches.append(Branch(key, b[0], b[1] if len(b) > 1 else b[0], ph))
        if name.lower() not in reg_of:
            transformers.append(Element(key, "transformer", b, nd, _yprim(dss)))
            continue
        rc, wdg = reg_of[name.lower()]
        dss.Transformers.Name(name)
        dss.Transformers.Wdg(wdg)
        lo, hi, nt = dss.Transformers.MinTap(), dss.Transformers.MaxTap(), dss.Transformers.NumTaps()
        step = (hi - lo) / nt
        tap0 = dss.Transformers.Tap()
        smin, smax = int(round((lo - 1.0) / step)), int(round((hi - 1.0) / step))
        yp = {}
        for s in range(smin, smax + 1):
            dss.Transformers.Tap(1.0 + s * step)
            dss.Solution.BuildYMatrix(0, 0)  # YPrim is only recomputed on a Y build
            dss.Circuit.SetActiveElement(f"Transformer.{name}")
            yp[s] = _yprim(dss)
        dss.Transformers.Tap(tap0)
        dss.Solution.BuildYMatrix(0, 0)
        regulators.append(Regulator(key, rc, wdg, step, smin, smax, b, nd, yp))

    capacitors: list[Element] = []
    for name in dss.Capacitors.AllNames():
        if name == "none":
            break
        dss.Circuit.SetActiveElement(f"Capacitor.{name}")
        if not dss.CktElement.Enabled():
            continue
        b, nd = _element_nodes(dss, node_index)
        capacitors.append(Element(orig("capacitor", name), "capacitor", b, nd, _yprim(dss)))

    vs_names = [n for n in dss.Vsources.AllNames() if n != "none"]
    if len(vs_names) != 1:
        raise PlantError(f"malformed feeder file {master}: expected one Vsource, found {len(vs_names)}")
    dss.Vsources.Name(vs_names[0])
    pu, kv = dss.Vsources.PU(), dss.Vsources.BasekV()
    ang, nph = dss.Vsources.AngleDeg(), dss.Vsources.Phases()
    dss.Circuit.SetActiveElement(f"Vsource.{vs_names[0]}")
    b, nd = _element_nodes(dss, node_index)
    ysrc = _yprim(dss)
    vmag = pu * kv * 1000.0 / (math.sqrt(3.0) if nph > 1 else 1.0)
    emf = vmag * np.exp(1j * np.deg2rad(ang - 120.0 * np.arange(nph)))
    src_nodes = nd[:nph]
    i_norton = ysrc[:nph, :nph] @ emf
    source = Source(vs_names[0], b[0], src_nodes, ysrc, nd, emf, i_norton)

    loads: list[LoadSpec] = []
    for name in dss.Loads.AllNames():
        if name == "none":
            break
        dss.Loads.Name(name)
        dss.Circuit.SetActiveElement(f"Load.{name}")
        if not dss.CktElement.Enabled():
            continue
        b, nd = _element_nodes(dss, node_index)
        nph = dss.CktElement.NumPhases()
        conn = "delta" if dss.Loads.IsDelta() else "wye"
        order = dss.CktElement.NodeOrder()
        if conn == "wye" and order[-1] != 0:
            raise PlantError(f"load {name}: ungrounded wye neutral is not supported")
        vlow = float(dss.Properties.Value("vlowpu")) if _has_prop(dss, "vlowpu") else 0.5
        loads.append(LoadSpec(
            orig("load", name), b[0], tuple(int(p) for p in order[:nph] if p != 0)
            if conn == "wye" else tuple(int(p) for p in order), conn, int(dss.Loads.Model()),
            float(dss.Loads.kV()), float(dss.Loads.kW()), float(dss.Loads.kvar()), int(nph),
            float(dss.Loads.Vminpu()), float(dss.Loads.Vmaxpu()), vlow, tuple(int(x) for x in nd)))

    return Feeder(master, digest, nodes, node_index, buses, bus_index, lines, line_elements, transformers,
                  regulators, capacitors, source, source.bus, loads, branches)


def _has_prop(dss, prop: str) -> bool:
    try:
        return prop.lower() in [p.lower() for p in dss.Element.AllPropertyNames()]
    except Exception:
        return False


def solve_tap_table(dss, feeder: Feeder, grid: np.ndarray) -> np.ndarray:
    """OpenDSS-solved regulator tap steps at each uniform load level of ``grid`` (controls active)."""
    if not feeder.regulators:
        return np.zeros((len(grid), 0), dtype=int)
    table = np.zeros((len(grid), len(feeder.regulators)), dtype=int)
    dss.Text.Command("Set controlmode=static")
    dss.Text.Command("Set maxcontroliter=200")
    dss.Text.Command("Set maxiterations=200")
    for gi, s in enumerate(grid):
        for r in feeder.regulators:
            dss.Transformers.Name(r.name)
            dss.Transformers.Wdg(r.winding)
            dss.Transformers.Tap(1.0)
        dss.Solution.LoadMult(float(s))
        dss.Solution.Solve()
        for ri, r in enumerate(feeder.regulators):
            dss.Transformers.Name(r.name)
            dss.Transformers.Wdg(r.winding)
            table[gi, ri] = int(round((dss.Transformers.Tap() - 1.0) / r.tap_step))
    dss.Solution.LoadMult(1.0)
    dss.Text.Command("Set controlmode=off")
    return table
