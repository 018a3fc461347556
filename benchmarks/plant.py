"""Plant benchmark: episodes per second of the batched solver against OpenDSSDirect, side by side.

An episode is three network states: the pre-fault power flow, the fault state, and the fault with one
relay breaker open. Both solvers get the same sampled episodes (load multipliers U(0.8, 1.2) times a
trend U(0.7, 1.3), a random bus, fault type the bus allows and Rf, one random relay opened) and read
the same outputs (relay line currents and relay bus voltages). Our figure is the steady state (the per
tap combination / open set impedance cache already filled by an untimed pass; best of three passes);
the cold pass is reported too. Both solver backends run on the same episodes: the default (the
compiled kernel where it builds: ``episodes_per_s``, ``backend``) and the numpy path
(``numpy_episodes_per_s``). ``max_rel_dev_current`` / ``_voltage``: the largest deviation from OpenDSS
over the OpenDSS episodes, in the terms the tests hold the plant to
(``opendss_ref.relative_deviation``: phasors; floors 1 A and the bus's nominal voltage).
"""

from __future__ import annotations

import json
import time

import numpy as np


def _config(config):
    from nestrelay.config import load_config  # the merged config (its presets and defaults)

    return load_config(config).data


def sample_episodes(feeder, n: int, rng, trend=(0.7, 1.3), local=(0.8, 1.2),
                    rf_bands=((0.1, 100.0), (100.0, 3000.0)), rf_weights=(0.8, 0.2), n_relays=5):
    from emulator.plant.types import FaultBatch, FaultType

    trend_v = rng.uniform(*trend, size=n)
    mult = trend_v[:, None] * rng.uniform(*local, size=(n, len(feeder.loads)))
    buses = [i for i, b in enumerate(feeder.buses) if b.name != feeder.source_bus]
    where = rng.choice(buses, size=n)
    ftype = np.zeros(n, dtype=int)
    for i, w in enumerate(where):
        allowed = [t for t in FaultType if t is not FaultType.NONE and t.allowed_on(feeder.buses[w].phases)]
        ftype[i] = int(allowed[rng.integers(len(allowed))])
    band = rng.choice(len(rf_bands), size=n, p=np.asarray(rf_weights) / np.sum(rf_weights))
    lo = np.log(np.asarray(rf_bands)[band, 0])
    hi = np.log(np.asarray(rf_bands)[band, 1])
    rf = np.exp(rng.uniform(lo, hi))
    faults = FaultBatch(np.ones(n, dtype=int), where, np.zeros(n), ftype, rf)
    open_relay = rng.integers(n_relays, size=n)
    return trend_v, mult, faults, open_relay


def run(quick: bool = False, config=None, seed=None) -> dict:
    from emulator.plant.feeder import Feeder
    from emulator.plant.opendss_ref import I_FLOOR_A, OpenDSSReference, relative_deviation
    from emulator.plant.solver import PlantSolver
    from emulator.plant.types import FaultBatch

    cfg = _config(config)
    fcfg = cfg.get("feeder", {})
    scen = cfg.get("scenario", {})
    rfc = scen.get("rf", {})
    rng = np.random.default_rng(0 if seed is None else seed)
    t0 = time.perf_counter()
    feeder = Feeder.from_dss(fcfg.get("dss", "ieee34"))
    import_s = time.perf_counter() - t0
    relay_lines = dict(fcfg["relay_lines"])   # the merged config's (the feeder's relays and their lines)
    n = 2000 if quick else 20000
    n_dss = 100 if quick else 500
    ls, lm, fb, open_relay = sample_episodes(
        feeder, n, rng, tuple(scen.get("trend_range", (0.7, 1.3))), tuple(scen.get("local_range", (0.8, 1.2))),
        tuple(map(tuple, rfc.get("bands", ((0.1, 100.0), (100.0, 3000.0))))),
        tuple(rfc.get("weights", (0.8, 0.2))), len(relay_lines))
    solver = PlantSolver(feeder, relay_lines)
    R = len(solver.relays)
    om = np.zeros((n, R), dtype=bool)
    om[np.arange(n), open_relay] = True

    def timed(s):
        def ours():
            pre = s.solve(lm, ls, None, None, keep_nodes=False)
            flt = s.solve(lm, ls, fb, None, warm=pre, keep_nodes=False)
            opn = s.solve(lm, ls, fb, om, warm=flt, keep_nodes=False)
            return pre, flt, opn

        t = time.perf_counter()
        ours()
        cold = time.perf_counter() - t
        best = float("inf")
        for _ in range(3):  # best of three: other processes may load the machine
            t = time.perf_counter()
            out = ours()
            best = min(best, time.perf_counter() - t)
        return out, best, cold

    (pre, flt, opn), ours_s, cold_s = timed(solver)
    if solver.backend == "numpy":
        np_s = ours_s
    else:
        np_out, np_s, _ = timed(PlantSolver(feeder, relay_lines, backend="numpy"))
        backend_dev = max(float(np.max(np.abs(a.i_a - b.i_a)) / float(np.max(np.abs(b.i_a))))
                          for a, b in zip((pre, flt, opn), np_out, strict=True))

    ref = OpenDSSReference(feeder, relay_lines)
    dev_i = dev_v = 0.0
    t = time.perf_counter()
    res = []
    for b in range(n_dss):
        res.append(ref.episode(lm[b], float(ls[b]), (1, int(fb.where[b]), 0.0, int(fb.ftype[b]),
                                                     float(fb.rf_ohm[b])), int(open_relay[b])))
    dss_s = time.perf_counter() - t
    for b in range(n_dss):
        for st, ours_st in zip(res[b], (pre, flt, opn), strict=True):
            ia, vv = st
            dev_i = max(dev_i, float(np.max(relative_deviation(ours_st.i_a[b], ia, I_FLOOR_A))))
            dev_v = max(dev_v, float(np.max(relative_deviation(ours_st.v_v[b], vv, ref.v_floor_relay))))
    ours_eps = n / ours_s
    dss_eps = n_dss / dss_s
    del FaultBatch
    return {
        "episodes_per_s": round(ours_eps, 1),
        "opendss_episodes_per_s": round(dss_eps, 1),
        "ratio": round(ours_eps / dss_eps, 1),
        "backend": solver.backend,
        "numpy_episodes_per_s": round(n / np_s, 1),
        "numpy_ratio": round(n / np_s / dss_eps, 1),
        "max_rel_dev_backends": 0.0 if solver.backend == "numpy" else backend_dev,
        "episodes": n,
        "opendss_episodes": n_dss,
        "states_per_episode": 3,
        "cold_episodes_per_s": round(n / cold_s, 1),
        "cached_networks": len(solver._groups),
        "max_iterations": max(pre.iterations, flt.iterations, opn.iterations),
        "max_rel_dev_current": dev_i,
        "max_rel_dev_voltage": dev_v,
        "feeder_import_s": round(import_s, 3),
        "tap_table_s": round(feeder.tap_table_s, 3),
    }


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--config", default=None)
    p.add_argument("--seed", type=int, default=None)
    a = p.parse_args()
    print(json.dumps(run(quick=a.quick, config=a.config, seed=a.seed), indent=2))
