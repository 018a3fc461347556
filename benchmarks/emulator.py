"""Emulator benchmark: simulated seconds of feeders per wall second on the virtual clock.

A feeder: five relays running the whole C firmware at 960 Hz, their breakers, the plant's samples,
every frame through python-can's ``virtual`` bus and the bus timing model. Measured in one run on the
same policies (untrained networks under the config's section 4a rules, exported as the pipeline
exports them: the firmware's cost does not depend on the weights), each figure the median of
``REPEATS`` runs (their values listed beside it, the machine's load average at the start):

* ``realtime_factor``: one feeder running one long episode of normal operation (its set-up
  excluded): simulated seconds per wall second, the issue's figure (goal: at least 100);
* ``feeder_seconds_per_s``: ``BATCH_FEEDERS`` feeders, each with its own nodes, bus (python-can
  channel) and bus clock, stepped side by side on one plant stepper with every relay in one C block
  (``emulator.cosim.run_lockstep``), each a long episode of normal operation: simulated feeder
  seconds per wall second; ``frames_per_s``: the frames all of them put through python-can per wall
  second;
* ``realtime_factor_cpu`` and ``feeder_seconds_per_cpu_s``: the same per second of this process's
  CPU time (what a loaded machine shares out least);
* ``campaign_realtime_factor``: a campaign of Table V's draw (every class, episodes one after the
  other on one feeder, each with its set-up: network states solved, relays prefilled), what
  ``nestrelay emulate`` does (its short fault episodes are mostly set-up), with
  ``campaign_frames_per_s``.
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import tempfile
import time
from pathlib import Path

BATCH_FEEDERS = 8     # feeders in the lockstep batch
REPEATS = 3           # runs of each figure; the median is reported


def _timed(fn) -> tuple[float, float, object]:
    """(wall s, CPU s, result) of ``fn()``."""
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w, time.process_time() - c, out


def run(quick: bool = False, config=None, seed=None) -> dict:
    from emulator.can.secoc import KeyStore
    from emulator.cosim import FeederEmulator, run_lockstep
    from nestrelay.config import load_config
    from nestrelay.emulation import emulator_config, feeder_setup
    from nestrelay.export_stage import export_untrained
    from nestrelay.pipeline import build_setup_or_fail, eval_config, int8_policies_for
    from trainer import evaluate as ev

    load = os.getloadavg()
    cfg = load_config(config, seed)
    plant = build_setup_or_fail(cfg)
    names = plant.section.names
    per_class = 10 if quick else 40
    long_s = 10.0 if quick else 60.0
    with tempfile.TemporaryDirectory(prefix="nestrelay-bench-emu-") as tmp:
        int8 = int8_policies_for(export_untrained(cfg, plant, Path(tmp)))
        tables = [int8[r].tables for r in names]
    ecfg = eval_config(cfg, per_class)
    setup = feeder_setup(plant, ecfg)
    ecfg_emu = emulator_config(cfg)
    keys = KeyStore.generate(names)

    # one feeder, one long episode of normal operation; then the lockstep batch of feeders
    steps = int(round(long_s * plant.f_hz * plant.samples_per_cycle))
    long_setup = dataclasses.replace(setup, horizon_steps=steps)
    quiet, _, s = ev.table_draw(plant, "no_fault", BATCH_FEEDERS, 0)
    ids = list(range(BATCH_FEEDERS))
    single, batch = [], []
    for _ in range(REPEATS):
        emu = FeederEmulator(long_setup, tables, ecfg_emu, keys)
        wall, cpu, out = _timed(lambda emu=emu: emu.run(quiet, lambda b: ev.episode_noise(plant, s, [b]), [0])[0])
        emu.close()
        single.append((out.steps * setup.dt_s, wall, cpu))
        feeders = [FeederEmulator(long_setup, tables, ecfg_emu, keys) for _ in ids]
        wall, cpu, outs = _timed(lambda f=feeders: run_lockstep(f, quiet, ev.episode_noise(plant, s, ids), ids))
        batch.append((sum(o.steps for o in outs) * setup.dt_s, wall, cpu, sum(f.stats.frames for f in feeders)))
        for f in feeders:
            f.close()

    # the campaign, as nestrelay emulate runs it
    emu = FeederEmulator(setup, tables, ecfg_emu, keys)
    sim_s = wall = 0.0
    for cname in ev.CLASSES:
        scen, _, sc = ev.table_draw(plant, cname, per_class, int(cfg.data["nested"]["seed"]) + 100)
        w, _, outs = _timed(lambda scen=scen, sc=sc: emu.run(scen, lambda b: ev.episode_noise(plant, sc, [b]),
                                                              range(len(scen))))
        wall += w
        sim_s += sum(o.steps for o in outs) * setup.dt_s
    frames = emu.stats.frames
    emu.close()

    def med(xs) -> float:
        return round(statistics.median(xs), 2)

    rf = [sim / w for sim, w, _ in single]
    fs = [sim / w for sim, w, _, _ in batch]
    return {"realtime_factor": med(rf), "realtime_factor_runs": [round(x, 2) for x in rf],
            "realtime_factor_cpu": med([sim / c for sim, _, c in single]), "simulated_s": round(single[0][0], 3),
            "feeder_seconds_per_s": med(fs), "feeder_seconds_per_s_runs": [round(x, 2) for x in fs],
            "feeder_seconds_per_cpu_s": med([sim / c for sim, _, c, _ in batch]),
            "frames_per_s": med([n / w for _, w, _, n in batch]), "batch_feeders": BATCH_FEEDERS,
            "batch_simulated_s": round(batch[0][0], 3), "repeats": REPEATS,
            "campaign_realtime_factor": round(sim_s / wall, 2), "campaign_simulated_s": round(sim_s, 3),
            "campaign_wall_s": round(wall, 3), "campaign_episodes": 4 * per_class,
            "campaign_frames_per_s": round(frames / wall, 1), "relays": len(names),
            "heartbeat_ms": ecfg_emu.heartbeat_ms, "sample_rate_hz": plant.samples_per_cycle * plant.f_hz,
            "bus": "virtual", "clock": "virtual", "load_average": [round(x, 2) for x in load],
            "config": cfg.path, "config_sha256": cfg.sha256, "goal_realtime_factor": 100}
