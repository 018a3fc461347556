"""Batched, event-driven phasor solver for a feeder imported by ``emulator.plant.feeder``.

The network equations are those OpenDSS solves: every element enters through its primitive admittance
(YPrim read from OpenDSS), the source through its Norton equivalent, and every load through OpenDSS's
piecewise load model (``Load.pas``): per load phase, with V the voltage across it,

- ``|V| <= vlowpu``: constant admittance Yeq (nominal);
- ``vlowpu < |V| <= vminpu``: current interpolated linearly in |V| between Yeq*Vlow and the nominal
  value at vminpu (our feeder files set vminpu 0.85 and OpenDSS's default vlowpu 0.5, as EPRI's IEEE 34
  model does; with ``vlowpu = 0`` this is a constant impedance that draws nominal power (PQ) or nominal
  current (constant |I|) at vminpu);
- ``|V| > vmaxpu``: constant admittance Yeq/vmaxpu^2 (PQ) or Yeq/vmaxpu (constant |I|);
- otherwise the model itself: constant PQ, constant Z, or constant |I| with the angle of V.

How it is fast:

- Per (regulator tap combination, set of open relay breakers) the network is cached, with every load
  replaced by its constant-impedance equivalent at the tap combination's load level (``s * Yeq``), and
  Kron-reduced to the load phases: ``u = u_s + j @ ZT`` gives every load phase's voltage (per unit of
  its base) from the loads' deviation currents ``j`` (their current minus that admittance's). De-energised
  islands are left out of the inverse, so their voltages and currents are exactly 0.
- The loads' deviation currents are iterated to a fixed point, one (episodes x P) @ (P x P) matrix
  product per cached network and iteration (episodes sorted by network), the load models evaluated
  in closed form whenever ``0 <= vlowpu < vminpu <= vmaxpu``: with ``t = 1 / clip(|u|, vlowpu, vmaxpu)``,
  ``j = (c0 - k f)*u`` where ``f`` is ``t^2`` (PQ) or ``t`` (constant |I|) above vminpu and
  ``la + lb t`` (the interpolated segment) at or below it; linear for constant Z.
- A fault is a low-rank change of Y on at most 6 nodes: a bus fault on the bus's faulted phases, a fault
  along a line on the line's two ends (the split point is Kron-eliminated into a 2n x 2n change, which
  also gives the exact current into the faulted line). It enters by the Woodbury identity per episode,
  as two small (k x P) products per iteration.
- Relay outputs are read from the converged currents at the relay nodes only (unless ``keep_nodes``).

``solve`` is stateless: the environment calls it when the network changes (pre-fault, inception, breaker
opening) for just the episodes that changed; ``warm=`` passes the previous state's load currents to start
the iteration from.
"""

from __future__ import annotations

import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from emulator.blas import one_blas_thread
from emulator.plant.feeder import GROUND, Feeder
from emulator.plant.types import FaultBatch, FaultPoint, FaultType, PlantError

KMAX = 6  # nodes touched by one fault's admittance change (a 3-phase line's two ends)
U_FLOOR_PU = 1e-12  # lower clip of a load phase's |u| (pu) where vlowpu = 0: keeps 1/|u| finite (its
                    # coefficient is 0 there); a dead island's u = 0 gives x = 0 either way
_KERNEL: list = []  # [(ffi, lib)] of the compiled kernel, or [None]
KERNEL_ERROR: list = []  # [why the kernel could not be built or loaded] after a failed _kernel()


def _kernel():
    """The compiled iteration kernel (``emulator.plant._kernel``: ``(ffi, lib)``), or None when it cannot
    be built or loaded (no compiler, no cffi): the numpy path is used then. Built by the package install,
    or here on first use in place when missing or older than its C sources (scratch dir, atomic move)."""
    if not _KERNEL:
        try:
            from emulator.plant.build_kernel import PLANT

            mod = PLANT.load()
            _KERNEL.append((mod.ffi, mod.lib))
        except Exception as exc:  # noqa: BLE001 - any failure to build or load means the numpy fallback
            _KERNEL.append(None)
            KERNEL_ERROR.append(f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
            warnings.warn(f"plant C kernel unavailable, using the numpy solver ({KERNEL_ERROR[0]})",
                          RuntimeWarning, stacklevel=2)
    return _KERNEL[0]


_NT = len(FaultType)


def _min_degree_order(struct: np.ndarray) -> np.ndarray:
    """Greedy minimum-degree elimination order of a symmetric structure (ties: lowest index)."""
    n = len(struct)
    adj = [set(np.flatnonzero(struct[i]).tolist()) - {i} for i in range(n)]
    left = set(range(n))
    order = []
    while left:
        k = min(left, key=lambda i: (len(adj[i]), i))
        for a in adj[k]:
            adj[a] |= adj[k] - {a}
            adj[a].discard(k)
        left.discard(k)
        adj[k] = set()
        order.append(k)
    return np.asarray(order, dtype=int)


def _symbolic_fill(struct: np.ndarray) -> np.ndarray:
    """Structure of L + U when ``struct`` (already in elimination order) is factored in order."""
    fill = struct.copy()
    np.fill_diagonal(fill, True)
    for k in range(len(fill)):
        nb = k + 1 + np.flatnonzero(fill[k, k + 1:])
        fill[np.ix_(nb, nb)] = True
    return fill


@dataclass
class RelayPhasors:
    """Phasors of one network state per episode.

    i_a: (B, R, 3) complex, each relay's line phase currents at its sending end (A), slots A, B, C;
         phases the line does not have are 0.
    v_v: (B, R, 3) complex, the relay bus's phase-to-neutral voltages (V) on the line's phases, others 0.
    v_nodes: (B, N) complex, every node voltage (``feeder.nodes`` order), or None.
    j_load: (B, n_load_phases) the converged load deviation currents (pass as ``warm=`` to the next solve), in
            the iteration's precision (complex64 when ``single``: a start point, half the memory traffic).
    iterations: the largest fixed-point iteration count over the batch.
    """

    relays: list[str]
    i_a: np.ndarray
    v_v: np.ndarray
    v_nodes: np.ndarray | None
    j_load: np.ndarray
    iterations: int


class PlantSolver:
    """Solve batches of network states of ``feeder`` and read the relays on ``relay_lines``.

    relay_lines: relay name -> line name, e.g. {"R1": "L19", ...}; relay order is sorted names.
    rf_min_ohm: fault resistances below this (including 0) are raised to it.
    tol: convergence tolerance on load-phase voltages, per unit of each load's voltage base (largest
         change of a real or imaginary part between iterations).
    chunk: episodes solved together (bounds the working set).
    threads: chunks solved in parallel Python threads (numpy releases the GIL); 1 by default, as a
             second thread loses on a machine whose other core is busy.
             While ``solve`` runs, numpy's OpenBLAS is set to one thread (restored on return): its
             matrix products here are small (tens of rows by P), and OpenBLAS's own threading of them
             costs far more than it gains, badly so on a loaded machine.
    single: iterate in complex64 (default when ``tol >= 5e-7``); the outputs are always evaluated in
            complex128 from the converged load currents.
    backend: "c", the compiled kernel (``emulator/plant/kernel/``: the fixed point per episode, each
             episode stopping at its own convergence, and the output products; default when it builds),
             or "numpy" (the vectorised path; the default when the kernel cannot be built). The kernel
             needs the closed-form load models (``fast_loads``); otherwise the numpy path runs.
    """

    def __init__(self, feeder: Feeder, relay_lines: dict[str, str], *, rf_min_ohm: float = 1e-4,
                 tol: float = 1e-6, max_iter: int = 300, chunk: int = 2048, single: bool | None = None,
                 threads: int = 1, backend: str | None = None):
        self.feeder = feeder
        if backend is None:
            backend = "c" if _kernel() is not None else "numpy"
        if backend not in ("c", "numpy"):
            raise PlantError(f"backend must be 'c' or 'numpy', got {backend!r}")
        if backend == "c" and _kernel() is None:
            raise PlantError("backend 'c': the compiled kernel could not be built or loaded")
        self.backend = backend
        self.rf_min = float(rf_min_ohm)
        self.tol = float(tol)
        self.max_iter = int(max_iter)
        self.chunk = int(chunk)
        self.threads = max(1, int(threads))
        # the iteration runs in complex64 unless the tolerance is near its resolution
        self.single = self.tol >= 5e-7 if single is None else bool(single)
        self._it_dtype = np.complex64 if self.single else np.complex128
        if not relay_lines:
            raise PlantError("no relay lines given")
        self.relays = sorted(relay_lines)
        self.relay_lines = []
        for r in self.relays:
            try:
                self.relay_lines.append(feeder.line(relay_lines[r]).name)
            except PlantError:
                raise PlantError(f"feeder.relay_lines: {r}'s line {relay_lines[r]!r} is not a line of "
                                 f"{feeder.path}") from None
        self.line_names = feeder.line_names
        self.n = feeder.n_nodes
        # tap combinations of the table -> ids, and each combination's load level (fold scale)
        if feeder.regulators and len(feeder.tap_grid):
            combos, inv = np.unique(feeder.tap_table, axis=0, return_inverse=True)
            inv = np.asarray(inv).reshape(-1)
            scale = np.array([float(np.mean(feeder.tap_grid[inv == c])) for c in range(len(combos))])
        else:
            combos = np.zeros((1, 0), dtype=int)
            inv = np.zeros(max(len(feeder.tap_grid), 1), dtype=int)
            scale = np.ones(1)
        self._combos = combos
        self._grid_combo = inv
        self._combo_scale = scale
        self._build_loads()
        self._build_y()
        self._build_relays()
        self._build_fault_tables()
        self._groups: dict[tuple[int, int], int] = {}
        n, p = self.n, self.n_br
        self._Z = np.zeros((0, n, n), dtype=complex)
        self._ZA = np.zeros((0, n, p), dtype=complex)
        self._AZ = np.zeros((0, p, n), dtype=complex)
        self._ZT = np.zeros((0, p, p), dtype=self._it_dtype)
        self._build_sparse()
        nl, nu = len(self._lcol), len(self._ucol)
        self._LV, self._UV, self._DV = (np.zeros((0, m), dtype=complex) for m in (nl, nu, n))
        self._LV32, self._UV32, self._DV32 = (np.zeros((0, m), dtype=np.complex64) for m in (nl, nu, n))
        self._VS = np.zeros((0, n), dtype=complex)
        self._US = np.zeros((0, p), dtype=complex)
        self._US64 = np.zeros((0, p), dtype=self._it_dtype)
        self._gscale = np.zeros(0)
        self._sym = True   # every cached Z symmetric (reciprocal network)
        self._relay_nodes = np.unique(np.concatenate([info[2] for info in self.relay_info]))

    # ---- set-up ---------------------------------------------------------------------------------
    def _build_loads(self):
        f = self.feeder
        rows = []
        for k, ld in enumerate(f.loads):
            if ld.model not in (1, 2, 5):
                raise PlantError(f"load {ld.name}: model {ld.model} is not supported (1, 2 or 5)")
            vbase = ld.vbase
            w1 = 1000.0 * ld.kw / ld.nphases
            q1 = 1000.0 * ld.kvar / ld.nphases
            yeq = (w1 - 1j * q1) / vbase ** 2
            vlow, v95 = ld.vlowpu * vbase, ld.vminpu * vbase
            yeq95 = yeq / ld.vminpu ** 2 if ld.vminpu != 0 else 0.0
            yeq105 = yeq / ld.vmaxpu ** 2 if ld.vmaxpu != 0 else yeq
            yeq105i = yeq / ld.vmaxpu if ld.vmaxpu != 0 else yeq
            ilow = yeq * vlow
            i95 = yeq95 * v95
            ibase = yeq * vbase
            dv = v95 - vlow
            m95 = (i95 - ilow) / dv if dv > 0 else 0.0
            m95i = (ibase - ilow) / dv if dv > 0 else 0.0
            # Curr = mult * (c0 + c1/|V| + c2/|V|^2) * V in regions: <=low, <=95, nominal, >105
            c = np.zeros((4, 3), dtype=complex)
            if ld.model == 2:
                c[:, 0] = yeq
            else:
                c[0, 0] = yeq
                if ld.model == 1:
                    c[1] = (m95, ilow - m95 * vlow, 0.0)
                    c[2, 2] = w1 - 1j * q1
                    c[3, 0] = yeq105
                else:
                    c[1] = (m95i, ilow - m95i * vlow, 0.0)
                    c[2, 1] = (w1 - 1j * q1) / vbase
                    c[3, 0] = yeq105i
            # per unit of vbase: yeff * vbase = c0*vb + c1/|u| + (c2/vb)/|u|^2
            cpu = c * np.array([vbase, 1.0, 1.0 / vbase])
            for a, b in ld.phase_branches():
                rows.append((ld.model, a, b, k, vbase, cpu, yeq, ld.vlowpu, ld.vminpu, ld.vmaxpu,
                             (w1 - 1j * q1) / vbase))
        # load phases in model order: constant Z, then PQ, then constant |I|
        rows.sort(key=lambda r: {2: 0, 1: 1, 5: 2}[r[0]])
        self.n_br = len(rows)
        model = np.array([r[0] for r in rows], dtype=int)
        self.br_model = model
        self.br_a = np.array([r[1] for r in rows], dtype=int)
        self.br_b = np.array([r[2] for r in rows], dtype=int)
        self.br_load = np.array([r[3] for r in rows], dtype=int)
        self.br_vbase = np.array([r[4] for r in rows], dtype=float)
        self._ivb = 1.0 / self.br_vbase
        self.br_cpu = np.array([r[5] for r in rows]).reshape(self.n_br, 4, 3).transpose(1, 2, 0).copy()
        self.br_yeq = np.array([r[6] for r in rows], dtype=complex)
        self.br_yv = self.br_yeq * self.br_vbase              # Yeq * vbase (A per unit voltage)
        self.br_ks = np.array([r[10] for r in rows], dtype=complex)   # S*/vbase (A at nominal)
        vlow = np.array([r[7] for r in rows], dtype=float)
        vmin = np.array([r[8] for r in rows], dtype=float)
        vmax = np.array([r[9] for r in rows], dtype=float)
        self.br_vlow, self.br_vmin, self.br_vmax = vlow, vmin, vmax
        nz, npq = int(np.sum(model == 2)), int(np.sum(model == 1))
        self._sl_z = slice(0, nz)
        self._sl_pq = slice(nz, nz + npq)
        self._sl_i = slice(nz + npq, self.n_br)
        nl = model != 2
        # closed-form load models need 0 <= vlowpu < vminpu <= vmaxpu on the nonlinear phases
        self.fast_loads = bool(np.all(vlow[nl] >= 0) and np.all(vlow[nl] < vmin[nl]) and
                               np.all(vmax[nl] >= vmin[nl]))
        # their coefficients (nonlinear phases [nz, P)): with t = 1 / clip(|u|, lo, hi) the load's
        # admittance over Yeq is t^2 (PQ) or t (constant |I|) above vminpu, and la + lb t at or below it
        # (OpenDSS's linear interpolation of the current between Yeq at vlowpu and nominal at vminpu;
        # below vlowpu the clip makes it Yeq)
        vl, vm = vlow[nz:], vmin[nz:]
        self._r_lo, self._r_hi, self._r_vmin = np.maximum(vl, U_FLOOR_PU), vmax[nz:], vm
        if self.fast_loads:
            i_vmin = np.where(model[nz:] == 1, 1.0 / vm, 1.0)     # current at vminpu over Yeq * vbase
            self._r_la = (i_vmin - vl) / (vm - vl)
            self._r_lb = vl * (1.0 - self._r_la)
        a = np.zeros((self.n, self.n_br))
        for j, (p, q) in enumerate(zip(self.br_a, self.br_b, strict=True)):
            if p != GROUND:
                a[p, j] += 1.0
            if q != GROUND:
                a[q, j] -= 1.0
        self.A = a

    def _stamp(self, y: np.ndarray, nodes: np.ndarray, yp: np.ndarray, sign: float = 1.0):
        keep = np.flatnonzero(nodes != GROUND)
        nd = nodes[keep]
        y[np.ix_(nd, nd)] += sign * yp[np.ix_(keep, keep)]

    def _build_y(self):
        f = self.feeder
        y = np.zeros((self.n, self.n), dtype=complex)
        for el in f.line_elements.values():
            self._stamp(y, el.nodes, el.yprim)
        for el in f.transformers + f.capacitors:
            self._stamp(y, el.nodes, el.yprim)
        self._stamp(y, f.source.element_nodes, f.source.yprim)
        # loads at their nominal admittance; each network adds (scale - 1) of it
        self.A_y0 = (self.A * self.br_yeq) @ self.A.T
        y += self.A_y0
        self.y_fixed = y
        self.i_src = np.zeros(self.n, dtype=complex)
        self.i_src[f.source.nodes] = f.source.i_norton
        # topology for energisation: bus adjacency through series elements
        self._bus_of_node = np.zeros(self.n, dtype=int)
        for bi, b in enumerate(f.buses):
            self._bus_of_node[list(b.nodes)] = bi
        self._edges = []  # (bus1 idx, bus2 idx, line name or None)
        for ln, line in f.lines.items():
            self._edges.append((f.bus_index[line.bus1], f.bus_index[line.bus2], ln))
        for el in f.transformers:
            bs = [f.bus_index[b] for b in el.buses]
            for b2 in bs[1:]:
                self._edges.append((bs[0], b2, None))
        for r in f.regulators:
            bs = [f.bus_index[b] for b in r.buses]
            for b2 in bs[1:]:
                self._edges.append((bs[0], b2, None))
        self._src_bus = f.bus_index[f.source.bus]
        # line data for faults along a line
        self._line_data = {}
        for ln, el in f.line_elements.items():
            nph = len(el.nodes) // 2
            yp = el.yprim
            y11, y12, y21, y22 = yp[:nph, :nph], yp[:nph, nph:], yp[nph:, :nph], yp[nph:, nph:]
            scale = np.abs(yp).max()
            if (np.abs(y12 - y21).max() > 1e-9 * scale or np.abs(y11 - y22).max() > 1e-9 * scale):
                raise PlantError(f"line {ln}: YPrim is not a symmetric pi section")
            ys = -y12
            yc2 = y11 + y12
            y_open = np.zeros_like(yp)
            y_open[nph:, nph:] = y22 - y21 @ np.linalg.solve(y11, y12)
            self._line_data[ln] = (nph, el.nodes, ys, yc2, yp, y_open)

    def _build_relays(self):
        f = self.feeder
        self.R = len(self.relays)
        self.relay_info = []
        for ln in self.relay_lines:
            line = f.lines[ln]
            el = f.line_elements[ln]
            nph = len(el.nodes) // 2
            slots = np.asarray([p - 1 for p in line.phases], dtype=int)
            self.relay_info.append((ln, nph, el.nodes, el.yprim[:nph, :], slots))

    def _build_fault_tables(self):
        """Per bus and fault type: the fault's nodes and its admittance pattern at 1 S; allowed types."""
        f = self.feeder
        nb = len(f.buses)
        self._bus_k = np.zeros((nb, 3), dtype=int)
        self._bus_pat = np.zeros((nb, _NT, 3, 3))
        self._bus_ok = np.zeros((nb, _NT), dtype=bool)
        for bi, bus in enumerate(f.buses):
            ph = tuple(p for p in bus.phases if p <= 3)
            self._bus_k[bi, :len(ph)] = [bus.nodes[bus.phases.index(p)] for p in ph]
            for t in FaultType:
                ok = t.allowed_on(bus.phases)
                self._bus_ok[bi, t] = ok
                if ok and t is not FaultType.NONE:
                    self._bus_pat[bi, t, :len(ph), :len(ph)] = self._fault_matrix(t, ph, 1.0, 1.0).real
        nl = len(self.line_names)
        self._line_ok = np.zeros((nl, _NT), dtype=bool)
        self._line_pat = {}
        for li, ln in enumerate(self.line_names):
            ph = f.lines[ln].phases
            pat = np.zeros((_NT, len(ph), len(ph)))
            for t in FaultType:
                ok = t.allowed_on(ph)
                self._line_ok[li, t] = ok
                if ok and t is not FaultType.NONE:
                    pat[t] = self._fault_matrix(t, ph, 1.0, 1.0).real
            self._line_pat[ln] = pat

    # ---- groups (tap combination, open set) -----------------------------------------------------
    def _group_id(self, combo: int, open_bits: int) -> int:
        """Row of the network (tap combination, open set) in the stacked caches; computed on first use."""
        key = (combo, open_bits)
        gi = self._groups.get(key)
        if gi is not None:
            return gi
        f = self.feeder
        s = float(self._combo_scale[combo])
        y = self.y_fixed + (s - 1.0) * self.A_y0
        for ri, reg in enumerate(f.regulators):
            self._stamp(y, reg.nodes, reg.yprim(int(self._combos[combo][ri])))
        open_lines = {self.relay_lines[r] for r in range(self.R) if open_bits >> r & 1}
        for ln in open_lines:
            nph, nodes, _ys, _yc2, yp, y_open = self._line_data[ln]
            self._stamp(y, nodes, yp, -1.0)
            self._stamp(y, nodes, y_open, 1.0)
        alive_bus = self._energised(open_lines)
        alive = np.flatnonzero(alive_bus[self._bus_of_node])
        z = np.zeros((self.n, self.n), dtype=complex)
        z[np.ix_(alive, alive)] = np.linalg.inv(y[np.ix_(alive, alive)])
        gi = len(self._groups)
        if gi >= len(self._Z):
            cap = max(16, 2 * len(self._Z))
            for name in ("_Z", "_ZA", "_AZ", "_ZT", "_VS", "_US", "_US64", "_gscale", "_LV", "_UV", "_DV",
                         "_LV32", "_UV32", "_DV32"):
                old = getattr(self, name)
                new = np.zeros((cap,) + old.shape[1:], dtype=old.dtype)
                new[:len(old)] = old
                setattr(self, name, new)
        # products with the incidence matrix A as gathers (no BLAS threading on the cold path)
        za = self._times_a(z)
        az = self._times_a(z.T).T
        vs = z @ self.i_src
        vb = self.br_vbase
        self._Z[gi], self._ZA[gi], self._AZ[gi] = z, za, az
        self._sym &= bool(np.abs(z - z.T).max() <= 1e-9 * np.abs(z).max())
        self._ZT[gi] = self._times_a(az).T / vb[None, :]
        self._LV[gi], self._UV[gi], self._DV[gi] = self._factor(y, alive)
        self._LV32[gi], self._UV32[gi], self._DV32[gi] = self._LV[gi], self._UV[gi], self._DV[gi]
        self._VS[gi], self._US[gi] = vs, self._times_a(vs[None, :])[0] / vb
        self._US64[gi] = self._US[gi]
        self._gscale[gi] = s
        self._groups[key] = gi
        return gi

    def _build_sparse(self):
        """One elimination order and LU pattern for every network (tap combination, open set).

        Every network's Y has the structure of the closed feeder or less (an open breaker only removes
        couplings, de-energised nodes drop out), so one minimum-degree order of that structure, and its
        symbolic fill, serves them all. The feeder is radial: the order eliminates from the leaves,
        and the factors keep about as many entries as Y (where the dense Kron reduction has P^2)."""
        f, n = self.feeder, self.n
        struct = np.abs(self.y_fixed) > 0
        for reg in f.regulators:
            nd = np.asarray(reg.nodes)[np.asarray(reg.nodes) != GROUND]
            struct[np.ix_(nd, nd)] = True
        struct |= struct.T
        perm = _min_degree_order(struct)
        iperm = np.empty(n, dtype=int)
        iperm[perm] = np.arange(n)
        fill = _symbolic_fill(struct[np.ix_(perm, perm)])
        low, up = np.tril(fill, -1), np.triu(fill, 1)
        self._perm, self._iperm, self._fill = perm, iperm, fill
        self._lptr = np.concatenate([[0], np.cumsum(low.sum(axis=1))]).astype(np.int32)
        self._lcol = np.nonzero(low)[1].astype(np.int32)
        self._uptr = np.concatenate([[0], np.cumsum(up.sum(axis=1))]).astype(np.int32)
        self._ucol = np.nonzero(up)[1].astype(np.int32)
        self._low, self._up = low, up

    def _factor(self, y: np.ndarray, alive: np.ndarray):
        """LU (no pivoting, in the shared elimination order) of the energised part of y: the values of
        the strict lower factor (unit diagonal), the strict upper factor, and the inverse pivots (0 on
        de-energised nodes, whose voltages are then exactly 0)."""
        perm, n = self._perm, self.n
        live = np.zeros(n, dtype=bool)
        live[alive] = True
        live = live[perm]
        a = y[np.ix_(perm, perm)] * (live[:, None] & live[None, :])
        for k in range(n):
            if live[k]:
                a[k + 1:, k] /= a[k, k]
                a[k + 1:, k + 1:] -= np.outer(a[k + 1:, k], a[k, k + 1:])
        scale = np.abs(a).max()
        if np.abs(a[~self._fill]).max(initial=0.0) > 1e-9 * scale:
            raise PlantError("network admittance matrix has fill outside the shared LU pattern")
        d = np.diag(a)
        dinv = np.zeros(n, dtype=complex)
        dinv[live] = 1.0 / d[live]
        return a[self._low], a[self._up], dinv

    def _times_a(self, m: np.ndarray) -> np.ndarray:
        """``m @ A`` for the load incidence matrix A (each column: +1 at br_a, -1 at br_b)."""
        out = np.zeros(m.shape[:-1] + (self.n_br,), dtype=np.result_type(m, float))
        pa, pb = self.br_a != GROUND, self.br_b != GROUND
        out[..., pa] += m[..., self.br_a[pa]]
        out[..., pb] -= m[..., self.br_b[pb]]
        return out

    def _energised(self, open_lines: set[str]) -> np.ndarray:
        nb = len(self.feeder.buses)
        adj = [[] for _ in range(nb)]
        for b1, b2, ln in self._edges:
            if ln is not None and ln in open_lines:
                continue
            adj[b1].append(b2)
            adj[b2].append(b1)
        seen = np.zeros(nb, dtype=bool)
        stack = [self._src_bus]
        seen[self._src_bus] = True
        while stack:
            u = stack.pop()
            for v in adj[u]:
                if not seen[v]:
                    seen[v] = True
                    stack.append(v)
        return seen

    # ---- faults ---------------------------------------------------------------------------------
    def fault_batch(self, points, ftypes, rf_ohm) -> FaultBatch:
        """A FaultBatch from per-episode FaultPoint (or None), fault type (name or FaultType) and Rf."""
        f = self.feeder
        B = len(points)
        kind = np.zeros(B, dtype=int)
        where = np.zeros(B, dtype=int)
        frac = np.zeros(B)
        ft = np.zeros(B, dtype=int)
        rf = np.broadcast_to(np.asarray(rf_ohm, dtype=float), (B,)).copy()
        ftypes = [ftypes] * B if isinstance(ftypes, str | FaultType) else list(ftypes)
        for i, (p, t) in enumerate(zip(points, ftypes, strict=True)):
            t = FaultType.parse(t) if isinstance(t, str) else FaultType(t)
            if p is None or t is FaultType.NONE:
                continue
            if not isinstance(p, FaultPoint):
                raise PlantError(f"fault point {p!r} is not a FaultPoint")
            ft[i] = int(t)
            if p.bus is not None:
                kind[i] = 1
                where[i] = f.bus_index[f.bus(p.bus).name]
            else:
                kind[i] = 2
                where[i] = self.line_names.index(f.line(p.line).name)
                frac[i] = p.fraction
        fb = FaultBatch(kind, where, frac, ft, rf)
        self._check_faults(fb)
        return fb

    def _check_faults(self, fb: FaultBatch):
        """Vectorised check; on a bad entry, the per-episode check names the first one."""
        kind = np.asarray(fb.kind)
        if not np.any(kind != 0):
            return
        where = np.asarray(fb.where).astype(np.int64)
        ft = np.asarray(fb.ftype).astype(np.int64)
        rf = np.asarray(fb.rf_ohm, dtype=float)
        fr = np.asarray(fb.fraction, dtype=float)
        on = kind != 0
        ok = ~on | (np.isfinite(rf) & (rf >= 0))
        ok &= ~on | ((ft >= 0) & (ft < _NT))
        ftc = np.clip(ft, 0, _NT - 1)
        nb, nl = len(self.feeder.buses), len(self.line_names)
        t = ft != 0
        b = (kind == 1) & t
        ok &= ~b | ((where >= 0) & (where < nb))
        ok &= ~b | self._bus_ok[np.clip(where, 0, nb - 1), ftc]
        ln = (kind == 2) & t
        ok &= ~ln | ((where >= 0) & (where < nl))
        ok &= ~ln | ((fr > 0.0) & (fr < 1.0))
        ok &= ~ln | self._line_ok[np.clip(where, 0, nl - 1), ftc]
        ok &= ~(on & t) | (kind == 1) | (kind == 2)
        if not np.all(ok):
            self._check_faults_slow(fb, np.flatnonzero(~ok))

    def _check_faults_slow(self, fb: FaultBatch, idx):
        f = self.feeder
        kind = np.asarray(fb.kind)
        for i in idx:
            rf = float(fb.rf_ohm[i])
            if not np.isfinite(rf) or rf < 0:
                raise PlantError(f"fault resistance must be >= 0 ohm, got {rf}")
            try:
                t = FaultType(int(fb.ftype[i]))
            except ValueError:
                raise PlantError(f"unknown fault type value {int(fb.ftype[i])}") from None
            if t is FaultType.NONE:
                continue
            if kind[i] == 1:
                w = int(fb.where[i])
                if not 0 <= w < len(f.buses):
                    raise PlantError(f"fault bus index {w} out of range")
                bus = f.buses[w]
                if not t.allowed_on(bus.phases):
                    raise PlantError(f"fault type {t.name} is not possible at bus {bus.name} "
                                     f"(phases {''.join('ABC'[p - 1] for p in bus.phases if p <= 3)})")
            elif kind[i] == 2:
                w = int(fb.where[i])
                if not 0 <= w < len(self.line_names):
                    raise PlantError(f"fault line index {w} out of range")
                line = f.lines[self.line_names[w]]
                fr = float(fb.fraction[i])
                if not 0.0 < fr < 1.0:
                    raise PlantError(f"fault fraction along line {line.name} must be in (0, 1), got {fr}")
                if not t.allowed_on(line.phases):
                    raise PlantError(f"fault type {t.name} is not possible on line {line.name} "
                                     f"(phases {''.join('ABC'[p - 1] for p in line.phases)})")
            else:
                raise PlantError(f"unknown fault kind {kind[i]}")

    def _fault_matrix(self, t: FaultType, phases: tuple[int, ...], rf: float,
                      g: float | None = None) -> np.ndarray:
        """Admittance of the fault between the point's conductors (in ``phases`` order) and ground.

        Grounded types: g on each faulted phase's diagonal. A phase-to-phase type: one resistor Rf
        between its two phases. ABC: three resistors Rf to a floating star point, which eliminated
        leaves ``g (I - J/3)`` among the three phases (J all ones): no current to ground."""
        n = len(phases)
        if g is None:
            g = 1.0 / max(rf, self.rf_min)
        yf = np.zeros((n, n), dtype=complex)
        pos = np.array([phases.index(p) for p in t.phases])
        if t.grounded:
            yf[pos, pos] += g
        elif len(pos) == 2:
            yf[np.ix_(pos, pos)] += g * np.array([[1.0, -1.0], [-1.0, 1.0]])
        elif len(pos) == 3:
            yf[np.ix_(pos, pos)] += g * (np.eye(3) - 1.0 / 3.0)
        else:
            raise PlantError(f"fault type {t.name}: no ungrounded fault on {len(pos)} phase(s)")
        return yf

    def _fault_updates(self, fb: FaultBatch, open_bits: np.ndarray):
        """Per episode: K (B, k) node indices, dY (B, k, k) (k <= KMAX), faulted line index (-1 if none)."""
        B = len(fb)
        kind = np.asarray(fb.kind)
        ft = np.asarray(fb.ftype).astype(np.int64)
        active = (kind != 0) & (ft != 0)
        fline = np.full(B, -1, dtype=int)
        if not np.any(active):
            return np.zeros((B, 1), dtype=int), np.zeros((B, 1, 1), dtype=complex), fline
        kk = KMAX if np.any(active & (kind == 2)) else 3
        K = np.zeros((B, kk), dtype=int)
        dY = np.zeros((B, kk, kk), dtype=complex)
        g = 1.0 / np.maximum(np.asarray(fb.rf_ohm, dtype=float), self.rf_min)
        where = np.asarray(fb.where).astype(np.int64)
        ib = np.flatnonzero(active & (kind == 1))
        if len(ib):
            K[ib, :3] = self._bus_k[where[ib]]
            dY[ib, :3, :3] = g[ib, None, None] * self._bus_pat[where[ib], ft[ib]]
        il = np.flatnonzero(active & (kind == 2))
        if len(il):
            relay_of_line = {ln: r for r, ln in enumerate(self.relay_lines)}
            frac = np.asarray(fb.fraction, dtype=float)
            for li in np.unique(where[il]):
                e = il[where[il] == li]
                ln = self.line_names[int(li)]
                nph, nodes, ys, yc2, yp, y_open = self._line_data[ln]
                fr = frac[e][:, None, None]
                yf = g[e, None, None] * self._line_pat[ln][ft[e]]
                ysa, yca = ys / fr, yc2 * fr
                ysb, ycb = ys / (1.0 - fr), yc2 * (1.0 - fr)
                r = relay_of_line.get(ln)
                is_open = (np.zeros(len(e), dtype=bool) if r is None
                           else (np.asarray(open_bits)[e] >> r & 1).astype(bool))
                opn = is_open[:, None, None]
                # sending end open: section a hangs from the split point only
                ya_closed = ysa + yca
                ya_open = ya_closed - ysa @ np.linalg.solve(ya_closed, ysa)
                ya_m = np.where(opn, ya_open, ya_closed)
                y11 = np.where(opn, 0.0, ya_closed)
                y1m = np.where(opn, 0.0, -ysa)
                base = np.where(opn, y_open, yp)
                ymm = ya_m + ysb + ycb + yf
                y22 = ysb + ycb
                y2m = -ysb
                left = np.concatenate([y1m, y2m], axis=1)               # (e, 2n, n)
                yr = np.zeros((len(e), 2 * nph, 2 * nph), dtype=complex)
                yr[:, :nph, :nph] = y11
                yr[:, nph:, nph:] = y22
                yr -= left @ np.linalg.solve(ymm, left.transpose(0, 2, 1))
                k = 2 * nph
                K[e, :k] = nodes
                dY[e, :k, :k] = yr - base
                fline[e] = int(li)
        return K, dY, fline

    # ---- solve ----------------------------------------------------------------------------------
    def solve(self, load_mult, load_scale, faults: FaultBatch | None = None, open_mask=None, *,
              warm: RelayPhasors | np.ndarray | None = None, keep_nodes: bool = True) -> RelayPhasors:
        """Solve one network state per episode.

        load_mult: (B, n_loads) multipliers of each load's kW and kvar (``feeder.loads`` order).
        load_scale: (B,) system load level; picks the regulator taps from the tap table.
        faults: FaultBatch or None (no faults). open_mask: (B, R) bool, relay breakers open.
        warm: a previous RelayPhasors (or its ``j_load``) of the same episodes to start from.
        """
        with one_blas_thread():
            return self._solve(load_mult, load_scale, faults, open_mask, warm, keep_nodes)

    def _solve(self, load_mult, load_scale, faults, open_mask, warm, keep_nodes) -> RelayPhasors:
        f = self.feeder
        lm = np.asarray(load_mult, dtype=float)
        if lm.ndim == 1:
            lm = lm[None, :]
        B = lm.shape[0]
        if lm.shape != (B, len(f.loads)):
            raise PlantError(f"load_mult must have shape (B, {len(f.loads)}), got {lm.shape}")
        if B and not (lm.min() >= 0 and lm.max() < np.inf):   # NaN fails the first test
            raise PlantError("load multipliers must be finite and >= 0")
        ls = np.broadcast_to(np.asarray(load_scale, dtype=float), (B,))
        if not np.all(np.isfinite(ls)):
            raise PlantError("load_scale must be finite")
        if open_mask is None:
            om = np.zeros((B, self.R), dtype=bool)
        else:
            om = np.asarray(open_mask, dtype=bool).reshape(B, self.R)
        open_bits = (om * (1 << np.arange(self.R))).sum(axis=1).astype(int)
        if faults is None:
            faults = FaultBatch(np.zeros(B, int), np.zeros(B, int), np.zeros(B), np.zeros(B, int),
                                np.zeros(B))
        if len(faults) != B:
            raise PlantError(f"faults has {len(faults)} episodes, load_mult has {B}")
        self._check_faults(faults)
        K, dY, fline = self._fault_updates(faults, open_bits)
        combo = self._grid_combo[f.tap_index(ls)] if len(f.tap_grid) else np.zeros(B, dtype=int)
        if isinstance(warm, RelayPhasors):
            warm = warm.j_load
        jw = None if warm is None else np.asarray(warm, dtype=self._it_dtype).reshape(B, self.n_br)

        # episodes sorted by network (stable; a radix sort for small keys), then cut into chunks
        key = combo * (1 << self.R) + open_bits
        order = np.argsort(key.astype(np.uint16) if B and key.max() < 1 << 16 else key, kind="stable")
        ks = key[order]
        first = np.ones(B, dtype=bool)
        first[1:] = ks[1:] != ks[:-1]
        gids = np.array([self._group_id(int(k >> self.R), int(k & ((1 << self.R) - 1))) for k in ks[first]],
                        dtype=np.int64)
        gid_ep = np.empty(B, dtype=np.int64)
        gid_ep[order] = gids[np.cumsum(first) - 1]
        iters = 0
        if self.backend == "c" and self.fast_loads:
            # the kernel writes every entry but the relay slots of phases a line does not have (no
            # zero-filling: calloc of recycled heap memory clears it)
            i_a = np.empty((B, self.R, 3), dtype=complex)
            v_v = np.empty((B, self.R, 3), dtype=complex)
            for r, info in enumerate(self.relay_info):
                missing = sorted(set(range(3)) - set(info[4].tolist()))
                if missing:
                    i_a[:, r, missing] = 0.0
                    v_v[:, r, missing] = 0.0
            v_nodes = np.empty((B, self.n), dtype=complex) if keep_nodes else None
            j_all = np.empty((B, self.n_br), dtype=self._it_dtype)
            slices = [order[s:s + self.chunk] for s in range(0, B, self.chunk)]
            return self._solve_c(slices, gid_ep, lm, K, dY, fline, om, jw, i_a, v_v, v_nodes, j_all)
        i_a = np.zeros((B, self.R, 3), dtype=complex)
        v_v = np.zeros((B, self.R, 3), dtype=complex)
        v_nodes = np.zeros((B, self.n), dtype=complex) if keep_nodes else None
        j_all = np.zeros((B, self.n_br), dtype=self._it_dtype)
        slices = [order[s:s + self.chunk] for s in range(0, B, self.chunk)]

        def run(sl):
            return self._solve_chunk(gid_ep[sl], lm[sl], K[sl], dY[sl], fline[sl], om[sl],
                                     None if jw is None else jw[sl], keep_nodes)

        if self.threads > 1 and len(slices) > 1:
            with ThreadPoolExecutor(self.threads) as pool:
                outs = list(pool.map(run, slices))
        else:
            outs = [run(sl) for sl in slices]
        for sl, out in zip(slices, outs, strict=True):
            i_a[sl], v_v[sl], vn, j_all[sl], it = out
            if keep_nodes:
                v_nodes[sl] = vn
            iters = max(iters, it)
        return RelayPhasors(list(self.relays), i_a, v_v, v_nodes, j_all, iters)

    def _loads_fast(self, u, x, cz, c0, kk, lo, hi, vmin, la, lb, rc, w):
        """Deviation currents x of the load phases at voltages u (closed-form models).

        Constant Z: ``cz*u``; PQ and constant |I|: ``(c0 - k f)*u`` with ``t = 1/clip(|u|, lo, hi)``
        and ``f = t^2`` (PQ) or ``t`` (constant |I|) where ``|u| > vmin``, else ``la + lb t``.
        rc: complex scratch whose imaginary part is 0 (f goes into its real part, so the product with
        k is complex-by-complex: no casting buffer); w: complex scratch.
        """
        sz, nz, ni = self._sl_z, self._sl_z.stop, self._sl_i.stop - self._sl_i.start
        np.multiply(cz, u[:, sz], out=x[:, sz])
        un = u[:, nz:]
        r = un.real * un.real
        r += un.imag * un.imag
        np.sqrt(r, out=r)
        above = r > vmin
        np.maximum(r, lo, out=r)
        np.minimum(r, hi, out=r)
        t = np.reciprocal(r, out=r)
        f = rc.real
        np.multiply(t, lb, out=f)
        f += la
        npq = r.shape[1] - ni
        f[:, :npq] = np.where(above[:, :npq], t[:, :npq] * t[:, :npq], f[:, :npq])
        if ni:
            f[:, npq:] = np.where(above[:, npq:], t[:, npq:], f[:, npq:])
        np.multiply(kk, rc, out=w)
        np.subtract(c0, w, out=w)
        np.multiply(w, un, out=x[:, nz:])

    def _loads_generic(self, u, x, c0, mult):
        """Deviation currents by the piecewise model's coefficients (any vlowpu)."""
        cf = self.br_cpu
        v2 = u.real * u.real + u.imag * u.imag
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.sqrt(v2)
            nom = cf[2, 0] + inv * (cf[2, 1] + inv * cf[2, 2])
            low = cf[1, 0] + inv * cf[1, 1]
            yeff = np.where(v2 > self.br_vmin ** 2, np.where(v2 > self.br_vmax ** 2, cf[3, 0], nom), low)
            yeff = np.where(v2 > self.br_vlow ** 2, yeff, cf[0, 0])
            np.multiply(c0 - mult * yeff, u, out=x)
        x[v2 == 0] = 0.0

    def _solve_chunk(self, gid, lm, K, dY, fline, om, jw, keep_nodes):
        """Episodes of a chunk (sorted by network): the fixed point, then the relay outputs."""
        b = lm.shape[0]
        P = self.n_br
        dt = self._it_dtype
        rt = np.float32 if dt == np.complex64 else np.float64
        cut = np.flatnonzero(np.diff(gid)) + 1
        starts = np.concatenate([[0], cut]).astype(int)
        ends = np.concatenate([cut, [b]]).astype(int)
        ranges = [(int(gid[s]), int(s), int(e)) for s, e in zip(starts, ends, strict=True)]
        fe = np.flatnonzero(np.any(dY != 0, axis=(1, 2)))
        faulted = len(fe) > 0
        allf = len(fe) == b
        if faulted:
            us = self._US[gid]                                            # (b, P) source voltages (pu)
            Kf, dYf, gf = K[fe], dY[fe], gid[fe]
            nf, kk, n = len(fe), K.shape[1], self.n
            rows = (gf[:, None] * n + Kf).ravel()
            zrows = np.take(self._Z.reshape(-1, n), rows, axis=0).reshape(nf, kk, n)     # Z[g][K, :]
            zkk = np.take_along_axis(zrows, Kf[:, None, :], axis=2)                     # Z[g][K, K]
            M = np.linalg.solve(np.eye(kk) + dYf @ zkk, dYf)                          # (f, k, k)
            W = np.take(self._ZA.reshape(-1, P), rows, axis=0).reshape(nf, kk, P)     # v_K per x
            vsk = self._VS.reshape(-1)[rows].reshape(nf, kk)
            if self._sym:   # Z symmetric: A^T Z[:, K] = W^T
                aK = W
            else:
                aK = self._AZ[gf[:, None, None], np.arange(P)[None, :, None], Kf[:, None, :]]
                aK = aK.transpose(0, 2, 1)
            # u = us - Qt^T (vsk + W x), Qt = M^T aK / vb (f, k, P): load voltage (pu) per fault current
            mv = np.matmul(M, vsk[:, :, None]).transpose(0, 2, 1)          # (f, 1, k)
            us[fe] -= np.matmul(mv, aK)[:, 0, :] * self._ivb
            Qt = np.matmul(np.ascontiguousarray(M.transpose(0, 2, 1), dtype=dt), aK.astype(dt))
            Qt *= self._ivb.astype(rt)
            Wc = W.astype(dt)
            us = us.astype(dt)
        else:
            us = self._US64[gid]
        x, it = self._iterate_numpy(ranges, gid, lm, us, fe, faulted, allf, Wc if faulted else None,
                                    Qt if faulted else None, jw)
        return self._outputs(x, it, gid, ranges, fe, faulted, vsk if faulted else None,
                             W if faulted else None, M if faulted else None, zrows if faulted else None,
                             gf if faulted else None, Kf if faulted else None, dY, fline, om, keep_nodes)

    def _solve_c(self, slices, gid, lm, K, dY, fline, om, jw, i_a, v_v, v_nodes, j_all) -> RelayPhasors:
        """Every state by the compiled kernel, one call per chunk (writing the outputs in place)."""
        ffi, lib = _kernel()
        B = lm.shape[0]
        keep = [self._kp["_arrays"]]

        def buf(a, dtype, t="double *"):
            a = np.ascontiguousarray(a, dtype=dtype)
            keep.append(a)
            return ffi.cast(t, ffi.from_buffer(a))

        pr = ffi.new("nrk_problem *")
        for name, val in self._kp.items():
            if name != "_arrays":
                setattr(pr, name, val)
        pr.max_iter, pr.tol = self.max_iter, self.tol
        pr.lv, pr.uv, pr.dv = (ffi.cast("void *", ffi.from_buffer(a)) for a in
                               ((self._LV32, self._UV32, self._DV32) if self.single else
                                (self._LV, self._UV, self._DV)))
        pr.lvd, pr.uvd, pr.dvd = (ffi.cast("double *", ffi.from_buffer(a)) for a in (self._LV, self._UV, self._DV))
        pr.gscale, pr.us, pr.vs, pr.z = (ffi.cast("double *", ffi.from_buffer(a))
                                         for a in (self._gscale, self._US, self._VS, self._Z))
        n, P = self.n, self.n_br
        if self._sym:   # (A^T Z)[p, node] = (Z A)[node, p]: rows of ZA, contiguous
            pr.za, pr.za_g, pr.za_k, pr.za_p = ffi.cast("double *", ffi.from_buffer(self._ZA)), n * P, P, 1
        else:
            pr.za, pr.za_g, pr.za_k, pr.za_p = ffi.cast("double *", ffi.from_buffer(self._AZ)), n * P, 1, n
        pr.gid = buf(gid, np.int64, "long long *")
        pr.lm, pr.n_loads = buf(lm, float), lm.shape[1]
        faulted = bool(dY.any())
        pr.k = K.shape[1] if faulted else 0
        if faulted:
            pr.K, pr.dY = buf(K, np.int64, "long long *"), buf(dY, complex)
            pr.fline = buf(fline, np.int64, "long long *")
        if jw is not None:
            jw = np.ascontiguousarray(jw)
            keep.append(jw)
            pr.warm = ffi.cast("void *", ffi.from_buffer(jw))
        pr.open = buf(om, np.uint8, "unsigned char *")
        iters = np.zeros(B, dtype=np.int32)
        pr.x, pr.iters = ffi.cast("void *", ffi.from_buffer(j_all)), ffi.cast("int *", ffi.from_buffer(iters))
        pr.ia, pr.vv = ffi.cast("double *", ffi.from_buffer(i_a)), ffi.cast("double *", ffi.from_buffer(v_v))
        if v_nodes is not None:
            pr.vn = ffi.cast("double *", ffi.from_buffer(v_nodes))

        def run(sl):
            q = ffi.new("nrk_problem *", pr[0])
            order = np.ascontiguousarray(sl, dtype=np.int64)
            q.order, q.b = ffi.cast("long long *", ffi.from_buffer(order)), len(order)
            return lib.nrk_solve(q, int(self.single))

        if self.threads > 1 and len(slices) > 1:
            with ThreadPoolExecutor(self.threads) as pool:
                its = list(pool.map(run, slices))
        else:
            its = [run(sl) for sl in slices]
        if min(its, default=0) < 0:
            raise PlantError("plant kernel: bad arguments, out of memory or a singular fault system")
        return RelayPhasors(list(self.relays), i_a, v_v, v_nodes, j_all, int(max(its, default=0)))

    @property
    def _kp(self):
        """Constants of the feeder handed to the kernel (built once): name -> cffi pointer, plus the
        arrays behind them under "_arrays"."""
        kp = getattr(self, "_kp_cache", None)
        if kp is None:
            ffi, _lib = _kernel()
            nz, P = self._sl_z.stop, self.n_br
            lo, hi, vmin, la, lb = (np.zeros(P) for _ in range(5))
            lo[nz:], hi[nz:], vmin[nz:], la[nz:], lb[nz:] = (self._r_lo, self._r_hi, self._r_vmin,
                                                             self._r_la, self._r_lb)
            ip = self._iperm
            R = self.R
            r_nodes = np.zeros((R, 6), dtype=np.int32)
            r_slot = np.zeros((R, 3), dtype=np.int32)
            r_y = np.zeros((R, 3, 6), dtype=complex)
            r_nph = np.zeros(R, dtype=np.int32)
            r_line = np.zeros(R, dtype=np.int32)
            for r, (ln, nph, nodes, yrow, slots) in enumerate(self.relay_info):
                r_line[r], r_nph[r] = self.line_names.index(ln), nph
                r_nodes[r, :2 * nph], r_slot[r, :nph], r_y[r, :nph, :2 * nph] = nodes, slots, yrow
            arrs = {"yv": np.ascontiguousarray(self.br_yv, dtype=complex),
                    "ks": np.ascontiguousarray(self.br_ks, dtype=complex), "lo": lo, "hi": hi,
                    "vmin": vmin, "la": la, "lb": lb,
                    "ivb": np.ascontiguousarray(self._ivb, dtype=float), "r_y": r_y,
                    "br_load": np.ascontiguousarray(self.br_load, dtype=np.int64),
                    "perm": self._perm.astype(np.int32), "iperm": ip.astype(np.int32),
                    "lptr": self._lptr, "lcol": self._lcol, "uptr": self._uptr, "ucol": self._ucol,
                    "pa": np.where(self.br_a != GROUND, ip[self.br_a], -1).astype(np.int32),
                    "pb": np.where(self.br_b != GROUND, ip[self.br_b], -1).astype(np.int32),
                    "r_line": r_line, "r_nph": r_nph, "r_nodes": r_nodes, "r_slot": r_slot}
            types = {np.dtype(np.int64): "long long *", np.dtype(np.int32): "int *"}
            kp = {k: ffi.cast(types.get(a.dtype, "double *"), ffi.from_buffer(a)) for k, a in arrs.items()}
            kp.update(n=self.n, P=P, nz=nz, ni0=self._sl_i.start, R=R)
            kp["_arrays"] = arrs
            self._kp_cache = kp
        return kp

    def _iterate_numpy(self, ranges, gid, lm, us, fe, faulted, allf, Wc, Qt, jw):
        """The fixed point in numpy, the whole chunk until its largest change is <= tol."""
        b = lm.shape[0]
        P = self.n_br
        dt = self._it_dtype
        rt = np.float32 if dt == np.complex64 else np.float64
        mult = lm[:, self.br_load].astype(rt)                              # (b, P)
        sg = self._gscale[gid].astype(rt)[:, None]
        yv = self.br_yv.astype(dt)
        c0 = sg * yv                                                      # folded admittance * vbase
        x = np.zeros((b, P), dtype=dt) if jw is None else jw.astype(dt)
        u = np.empty((b, P), dtype=dt)
        u_old = np.empty((b, P), dtype=dt)
        if self.fast_loads:
            sz, nz = self._sl_z, self._sl_z.stop
            lp = (c0[:, sz] - mult[:, sz] * yv[sz], c0[:, nz:], mult[:, nz:] * self.br_ks[nz:].astype(dt),
                  *(a.astype(rt) for a in (self._r_lo, self._r_hi, self._r_vmin, self._r_la, self._r_lb)),
                  np.zeros((b, P - nz), dtype=dt), np.empty((b, P - nz), dtype=dt))
        else:
            lp = c0, mult
        ZT = self._ZT
        tol = self.tol
        it = 0
        for it in range(1, self.max_iter + 1):  # noqa: B007
            for g, s, e in ranges:
                np.matmul(x[s:e], ZT[g], out=u[s:e])
            u += us
            if faulted:
                if allf:
                    t = np.matmul(Wc, x[:, :, None]).transpose(0, 2, 1)   # (b, 1, k)
                    u -= np.matmul(t, Qt)[:, 0, :]
                else:
                    t = np.matmul(Wc, x[fe, :, None]).transpose(0, 2, 1)
                    u[fe] -= np.matmul(t, Qt)[:, 0, :]
            if self.fast_loads:
                self._loads_fast(u, x, *lp)
            else:
                self._loads_generic(u, x, *lp)
            if it > 1:
                np.subtract(u_old, u, out=u_old)
                if not np.abs(u_old.view(rt)).max() > tol:
                    break
            u_old, u = u, u_old
        return x.astype(complex), it

    def _outputs(self, x, it, gid, ranges, fe, faulted, vsk, W, M, zrows, gf, Kf, dY, fline, om, keep_nodes):
        """Relay phasors (and node voltages) from the converged load currents, in complex128."""
        b = x.shape[0]
        # outputs at the relay nodes (or all nodes)
        rn = np.arange(self.n) if keep_nodes else self._relay_nodes
        vn = self._VS[gid[:, None], rn[None, :]]
        for g, s, e in ranges:
            vn[s:e] += x[s:e] @ self._ZA[g][rn].T
        if faulted:
            vk = vsk + np.matmul(W, x[fe][:, :, None])[:, :, 0]
            corr = np.matmul(M, vk[:, :, None])                            # (f, k, 1)
            if self._sym:
                zk = zrows[:, :, rn]                                       # (f, k, n_out)
            else:
                zk = self._Z[gf[:, None, None], rn[None, :, None], Kf[:, None, :]].transpose(0, 2, 1)
            vn[fe] -= np.matmul(corr.transpose(0, 2, 1), zk)[:, 0, :]
        full = np.zeros((b, self.n), dtype=complex)
        full[:, rn] = vn
        i_a = np.zeros((b, self.R, 3), dtype=complex)
        v_v = np.zeros((b, self.R, 3), dtype=complex)
        for r, (ln, nph, nodes, yrow, slots) in enumerate(self.relay_info):
            vl = full[:, nodes]                                  # (b, 2n)
            cur = vl @ yrow.T                                    # (b, n)
            if faulted:
                li = self.line_names.index(ln)
                on = np.flatnonzero(fline == li)
                if len(on):
                    cur[on] += np.einsum("bij,bj->bi", dY[on, :nph, :2 * nph], vl[on])
            cur[om[:, r]] = 0.0
            i_a[:, r, slots] = cur
            v_v[:, r, slots] = vl[:, :nph]
        return i_a, v_v, (full if keep_nodes else None), x, it
