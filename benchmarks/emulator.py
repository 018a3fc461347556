"""Emulator benchmark: simulated seconds of one feeder per wall second on the virtual clock.

One feeder: five relays running the whole C firmware at 960 Hz, their breakers, the plant's samples,
every frame through python-can's ``virtual`` bus and the bus timing model. Two figures, measured in
one run on the same policies (untrained networks under the config's section 4a rules, exported as the
pipeline exports them: the firmware's cost does not depend on the weights):

* ``realtime_factor``: one feeder running, one long episode of normal operation (its set-up
  excluded): the issue's figure;
* ``campaign_realtime_factor``: a campaign of Table V's draw (every class, episodes one after the
  other, each with its set-up: network states solved, relays prefilled), what ``nestrelay
  emulate`` does; its short fault episodes are mostly set-up.

``frames_per_s``: frames through python-can per wall second in the campaign. The issue's goal is
``realtime_factor`` >= 100.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path


def run(quick: bool = False, config=None, seed=None) -> dict:
    from emulator.can.secoc import KeyStore
    from emulator.cosim import FeederEmulator
    from nestrelay.config import load_config
    from nestrelay.emulation import emulator_config, feeder_setup
    from nestrelay.export_stage import export_untrained
    from nestrelay.pipeline import build_setup_or_fail, eval_config, int8_policies_for
    from trainer import evaluate as ev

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
    keys = KeyStore.generate(names)
    emu = FeederEmulator(setup, tables, emulator_config(cfg), keys)
    sim_s = wall = 0.0
    frames0 = emu.stats.frames
    for cname in ev.CLASSES:
        scen, _, s = ev.table_draw(plant, cname, per_class, int(cfg.data["nested"]["seed"]) + 100)
        t = time.perf_counter()
        outs = emu.run(scen, lambda b, s=s: ev.episode_noise(plant, s, [b]), range(len(scen)))
        wall += time.perf_counter() - t
        sim_s += sum(o.steps for o in outs) * setup.dt_s
    frames = emu.stats.frames - frames0
    emu.close()
    # one long episode of normal operation
    steps = int(round(long_s * plant.f_hz * plant.samples_per_cycle))
    long_emu = FeederEmulator(dataclasses.replace(setup, horizon_steps=steps), tables, emulator_config(cfg), keys)
    scen, _, s = ev.table_draw(plant, "no_fault", 1, 0)
    t = time.perf_counter()
    out = long_emu.run(scen, lambda b: ev.episode_noise(plant, s, [b]), [0])[0]
    long_wall = time.perf_counter() - t
    long_emu.close()
    return {"realtime_factor": round(out.steps * setup.dt_s / long_wall, 2),
            "simulated_s": round(out.steps * setup.dt_s, 3),
            "campaign_realtime_factor": round(sim_s / wall, 2), "campaign_simulated_s": round(sim_s, 3),
            "campaign_wall_s": round(wall, 3), "campaign_episodes": 4 * per_class,
            "frames_per_s": round(frames / wall, 1), "relays": len(names),
            "heartbeat_ms": emulator_config(cfg).heartbeat_ms,
            "sample_rate_hz": plant.samples_per_cycle * plant.f_hz, "bus": "virtual", "clock": "virtual",
            "config": cfg.path, "config_sha256": cfg.sha256, "goal_realtime_factor": 100}
