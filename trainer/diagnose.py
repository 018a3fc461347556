"""Diagnostics: the learned relays against their teacher on one relay's cases, and one episode traced.

Both run the evaluation's own machinery (``trainer.evaluate``: the same sampler, simulator, breakers
and failure rules) on ``n`` episodes of one relay's zone and class, drawn with ``seed`` (scenarios)
and run with ``seed`` (noise: one stream per episode), so a trace of one episode alone reproduces
the episode that ``versus`` listed.

* ``versus``: the failures of every bank (the learned policies, their teacher:
  ``trainer/teacher.py`` with the config's ``[teacher]`` settings) by (relay, kind), and the
  episodes that only the first bank fails, with the fault's resistance, type and inception.
* ``trace``: per sample of one episode, the watched relay's action, its teacher's action on the same
  observation, its newest phase currents and voltages (pu of the observation), its breaker and
  counter features, and every relay's action.

Why: a learner's failure beyond its teacher's is a decision it copied badly, which one traced
episode shows sample by sample (docs/experiments.md lists what such traces found).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from emulator.plant.scenarios import EvalClass, Scenarios
from trainer.evaluate import EvalConfig, _batched, episode_noise, episode_row, kind_counts
from trainer.failures import episode_failed
from trainer.setup import Setup
from trainer.sim import FeederSim


def zone_scenarios(plant: Setup, relay: str, cls: EvalClass, n: int, seed: int) -> Scenarios:
    """``n`` episodes of ``cls`` for ``relay`` (its zone's faults, its backup cases, ...)."""
    if relay not in plant.section.names:
        raise ValueError(f"unknown relay {relay!r} (expected one of {', '.join(plant.section.names)})")
    return plant.sampler.sample(np.random.default_rng(seed), n, cls=cls, relay=relay)


def versus(plant: Setup, banks: dict, scen: Scenarios, cfg: EvalConfig, seed: int, listed: int = 40) -> dict:
    """Failures of each bank on the same episodes; the episodes only the first bank fails (at most
    ``listed`` of them) with their fault and every bank's trip steps."""
    names = plant.section.names
    res = {m: _batched(plant, bank, scen, cfg, seed) for m, bank in banks.items()}
    failed = {m: episode_failed(r.kinds) for m, r in res.items()}
    first, *others = list(banks)
    only = failed[first].copy()
    for m in others:
        only &= ~failed[m]
    rows = [{**episode_row(plant, scen, res[first], b), "trip_step": {m: res[m].record.trip_step[b].tolist()
                                                                        for m in banks}}
            for b in np.flatnonzero(only)[:listed]]
    return {"episodes": len(scen), "seed": seed,
            "failed": {m: int(f.sum()) for m, f in failed.items()},
            "kinds": {m: kind_counts(r.kinds, names) for m, r in res.items()},
            f"only_{first}": int(only.sum()), "listed": rows}


def trace(plant: Setup, bank, teacher: Callable, scen: Scenarios, cfg: EvalConfig, seed: int, episode: int,
          watch: str, lo: int = 0, hi: int = 100) -> dict:
    """Samples ``lo``..``hi - 1`` of ``episode`` of ``scen``, run alone with its own noise stream as
    ``versus`` runs it. The trace runs to ``hi`` even where the evaluation ends the episode (settled:
    its fault cleared ``settle_cycles`` before), so a trip it reports after that point is not in the
    evaluation's record."""
    names = plant.section.names
    if watch not in names:
        raise ValueError(f"unknown relay {watch!r} (expected one of {', '.join(names)})")
    if not 0 <= episode < len(scen):
        raise ValueError(f"episode {episode} is not among the {len(scen)} episodes drawn")
    k = names.index(watch)
    part = scen.subset(np.array([episode]))
    e = 0
    horizon = int(round(cfg.horizon_cycles * plant.samples_per_cycle))
    sim = FeederSim(plant, horizon, np.random.default_rng(seed))
    sim.reset(part, episode_noise(plant, seed, [episode]))
    bank.reset(len(part))
    h = plant.agent.history
    rows = []
    for n in range(min(hi, horizon)):
        acts, trips = bank.decide(sim)
        if n >= lo:
            o = sim.obs[e, k]
            x = o[: 6 * h].reshape(h, 6)
            rows.append({"n": n, "action": int(acts[e, k]), "teacher": int(teacher(sim.obs[e:e + 1, k])[0]),
                         "i_pu": x[-1, :3].round(3).tolist(), "v_pu": x[-1, 3:].round(3).tolist(),
                         "tail": o[6 * h:].round(3).tolist(), "actions": acts[e].tolist()})
        sim.step(acts, trips)
    rec = sim.record()
    return {"episode": episode, "seed": seed, "watch": watch, "fault_step": int(rec.fault_step[e]),
            "cleared_step": int(rec.cleared_step[e]),
            "cleared_by": names[rec.cleared_by[e]] if rec.cleared_by[e] >= 0 else None,
            "trip_step": dict(zip(names, rec.trip_step[e].tolist(), strict=True)), "samples": rows}
