"""The emulator stage: the exported int8 firmware of every relay on a CAN bus, on the evaluation's
episodes, against ``evaluate``'s ``rl_int8`` on the same episodes.

Per class (Table V's draw: the same seed, episodes and noise as ``nestrelay evaluate``), every
episode runs in the emulator (emulator/cosim.py) and, batched, in the evaluation's simulator with the
same firmware policies (``rl_int8``). With no fault injected and the same breaker timing every
relay's trip sample must be the same in both (``agreement``). The emulator's own results: which
faults inside the section were cleared and by whom, those beyond protection (every breaker able to
clear them failed), spurious and unauthorized operations, response times over the bus (from the
emulator's records and, independently, from the CAN log), frame latencies and bus load.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nestrelay.errors import UserError
from nestrelay.pipeline import build_setup_or_fail, eval_config, typed_section

CLASS_NAMES = ("local_fault", "backup", "remote_fault", "no_fault")
LISTED_EPISODES = 20              # uncleared episodes listed per class (their numbers, for diagnosis)


def emulator_config(config):
    from emulator.config import EmulatorConfig

    return typed_section(config, "emulator", EmulatorConfig.from_dict)


def feeder_setup(plant, ecfg, noise_pu: float | None = None):
    """The co-simulation's view of the plant (emulator.cosim.FeederSetup); ``noise_pu`` in place of the
    config's waveform noise (``--inject noise=PU``)."""
    import dataclasses

    from emulator.cosim import FeederSetup
    from emulator.plant.stepper import PlantStepper

    names = tuple(plant.section.names)
    parents = tuple(names.index(plant.section.relays[r].parent) if plant.section.relays[r].parent else -1
                    for r in names)
    cal, spc = plant.calibration, plant.samples_per_cycle
    wave = plant.waveform if noise_pu is None else dataclasses.replace(plant.waveform, noise_pu=float(noise_pu))
    return FeederSetup(names=names, parents=parents,
                       stepper=PlantStepper(plant.solver, plant.section, wave, cal.full_scale, cal.present),
                       samples_per_cycle=spc, f_hz=plant.f_hz, op_steps=plant.agent.op_steps(spc),
                       horizon_steps=int(round(ecfg.horizon_cycles * spc)),
                       settle_steps=int(round(ecfg.settle_cycles * spc)))


def load_keys(path: Path | None, names, out: Path):
    """The per-node keys: ``path`` if given, else ``out/keys.toml`` (made with fresh random keys the
    first time)."""
    from emulator.can.secoc import KeyStore
    from export.common import write_atomic

    if path is None:
        path = out / "keys.toml"
        if not path.exists():
            write_atomic(path, KeyStore.generate(list(names)).to_toml())
    try:
        return KeyStore.load(path, list(names)), path
    except (OSError, ValueError) as exc:
        raise UserError(str(exc).splitlines()[0]) from None


def _outcome_stats(plant, outcomes) -> dict:
    """Clearing, beyond-protection, spurious and unauthorized counts from the emulator's outcomes."""
    from emulator.plant.section import Zone
    from emulator.plant.stepper import clearing_tables

    zone = plant.section.zone_table()
    clears, _ = clearing_tables(plant.section)
    c = {"faults": 0, "cleared_primary": 0, "cleared_backup": 0, "uncleared": 0, "faults_beyond_protection": 0,
         "spurious_trips": 0, "unauthorized_breaker_operations": 0, "uncleared_episodes": []}
    for ep in outcomes:
        c["unauthorized_breaker_operations"] += ep.unauthorized
        own = ep.owner
        for r in np.flatnonzero(ep.trip_step >= 0):
            if own >= 0 and ep.cleared_step >= 0 and r == ep.cleared_by:
                continue             # the trip that cleared the section's fault (a remote backup's where nearer failed)
            s = int(ep.trip_step[r])
            present = own >= 0 and s >= ep.fault_step and (ep.cleared_step < 0 or s <= ep.cleared_step)
            if not present or zone[own + 1, r] == Zone.OUTSIDE:
                c["spurious_trips"] += 1
        if own < 0:
            continue
        c["faults"] += 1
        able = clears[own + 1]
        if ep.cleared_step >= 0:
            c["cleared_primary" if ep.cleared_by == own else "cleared_backup"] += 1
        elif ep.stuck[able].all():
            c["faults_beyond_protection"] += 1
        else:
            c["uncleared"] += 1
            c["uncleared_episodes"].append(ep.episode)
    c["faults_cleared"] = c["cleared_primary"] + c["cleared_backup"]
    c["clearing_s"] = [float(ep.open_s[ep.cleared_by] - ep.t_inception_s) for ep in outcomes
                       if ep.owner >= 0 and ep.cleared_step >= 0 and ep.cleared_by >= 0
                       and not math.isnan(ep.open_s[ep.cleared_by])]
    c["uncleared_episodes"] = c["uncleared_episodes"][:LISTED_EPISODES]
    return c


def trip_wait_stats():
    """The emulator's bus statistics, with every delivered trip frame's latency (queued -> end of its
    transmission; a lost or corrupted frame has none) and its wait for the bus (queued -> start of its
    transmission): the delay other traffic (a flood) imposes on a trip frame."""
    from emulator.cosim import BusStats

    class TripWaitStats(BusStats):
        def __init__(self):
            super().__init__()
            self.trip_latency_s: list[float] = []
            self.trip_wait_s: list[float] = []

        def add(self, kind: str, tx) -> None:
            super().add(kind, tx)
            if kind == "TRIP" and tx.delivered:
                self.trip_latency_s.append(tx.t_end_s - tx.t_queue_s)
                self.trip_wait_s.append(tx.queue_delay_s)

    return TripWaitStats()


def parse_injections(texts, names, where: str | None = None) -> list:
    """``--inject`` texts -> emulator.inject.Inject; a bad one is a one-line UserError (prefixed with
    ``where``, e.g. the config key, if given)."""
    from emulator.config import EmulatorError
    from emulator.inject import parse_inject

    try:
        return [parse_inject(text, names) for text in texts]
    except EmulatorError as exc:
        raise UserError(str(exc) if where is None else f"{where}: {exc}") from None


@dataclass(frozen=True)
class Loaded:
    """What every emulator run on one set of policies shares: the plant, the int8 firmware policies and
    their bank in the evaluation's simulator (``rl_int8``)."""

    plant: object
    int8: dict
    bank: object


def checked_export(policies_dir: Path, names) -> dict:
    """The export's int8 firmware policies (hash-checked), every relay of ``names`` with its tables."""
    from nestrelay.pipeline import int8_policies_for

    int8 = int8_policies_for(policies_dir)
    if int8 is None:
        raise UserError(f"--policies: no export in {Path(policies_dir) / 'export'} (run nestrelay export first)")
    missing = [r for r in names if r not in int8]
    if missing:
        raise UserError(f"{Path(policies_dir) / 'export'}: no firmware tables for {', '.join(missing)}")
    return int8


def load_policies_for_emulation(config, policies_dir: Path, int8: dict | None = None) -> Loaded:
    """The plant built from ``config`` and the export's int8 policies (``checked_export`` unless given),
    shown to hold the plant's section 4a rules (``firmware_bank``)."""
    from nestrelay.export_stage import firmware_bank

    int8 = int8 if int8 is not None else checked_export(policies_dir, config_relays(config))
    plant = build_setup_or_fail(config)
    if plant.section.names != config_relays(config):
        raise RuntimeError(f"the section's relays {plant.section.names} are not the config's")
    return Loaded(plant, int8, firmware_bank(plant, int8))


def config_relays(config) -> list[str]:
    """The section's relays as the config names them (``plant.section.names``, before a plant is built)."""
    return sorted(config.data["feeder"]["relay_lines"])


def run_emulation(config, policies_dir: Path, out: Path, classes=CLASS_NAMES, episodes: int | None = None,
                  bus: str = "virtual", channel: str | None = None, clock: str = "virtual",
                  log_path: Path | None = None, keys_path: Path | None = None, progress: bool = True,
                  keep: list | None = None, inject: tuple[str, ...] = (), loaded: Loaded | None = None,
                  plots: bool = True) -> dict:
    """Run the classes' episodes in the emulator; returns the report's ``emulator`` section (and appends
    every episode's ``EpisodeOutcome`` to ``keep`` if given). ``loaded``: the plant and policies of an
    earlier run on the same ``policies_dir`` (a campaign); ``plots``: write ``bus_response_times.png``."""
    import can
    from tqdm.auto import tqdm

    from emulator.can.bus import BusKind
    from emulator.config import Clock, EmulatorError
    from emulator.cosim import FeederEmulator
    from emulator.recorder import EpisodeTimes, response_ms, stats_ms, times_from_log
    from trainer import evaluate as ev
    from trainer.failures import episode_failed

    # the flags, the export and the key file first, before the plant is built (seconds)
    ecfg = eval_config(config, episodes)
    emu = emulator_config(config)
    names = config_relays(config)
    for cname in classes:
        if cname not in CLASS_NAMES:
            raise UserError(f"--class: unknown class {cname!r} (expected one of {', '.join(CLASS_NAMES)}, all)")
    try:
        bus_kind, clock_kind = BusKind.parse(bus), Clock.parse(clock)
    except (EmulatorError, ValueError) as exc:
        raise UserError(str(exc)) from None
    from emulator.inject import InjectKind

    injects = parse_injections(inject, names)
    kinds = {i.kind: i.value for i in injects}
    if len(kinds) != len(injects):
        raise UserError("--inject: each kind at most once")
    int8 = loaded.int8 if loaded is not None else checked_export(policies_dir, names)
    if log_path is not None:
        log_path = Path(log_path)
        if not log_path.parent.is_dir():
            raise UserError(f"--log {log_path}: no such folder {log_path.parent}")
        if log_path.is_dir():
            raise UserError(f"--log {log_path}: is a folder")
    out.mkdir(parents=True, exist_ok=True)
    keys, keys_file = load_keys(keys_path, names, out)
    loaded = loaded or load_policies_for_emulation(config, policies_dir, int8)
    plant, bank = loaded.plant, loaded.bank
    setup = feeder_setup(plant, ecfg, kinds.get(InjectKind.NOISE))
    seed = int(config.data["nested"]["seed"]) + 100       # the evaluation's seed (nestrelay evaluate)
    partial = None
    writer = None
    if log_path is not None:
        partial = log_path.with_name(f".{log_path.stem}.partial{log_path.suffix or '.log'}")
        try:
            writer = can.Logger(str(partial))
        except (OSError, ValueError) as exc:
            raise UserError(f"--log {log_path}: cannot write it ({exc})") from None
    try:
        emulator = FeederEmulator(setup, [int8[r].tables for r in names], emu, keys, bus_kind, channel, clock_kind,
                                  logger=writer.on_message_received if writer is not None else None,
                                  inject=injects, seed=seed)
    except ValueError as exc:           # EmulatorError, the CAN layer's CanConfigError
        if writer is not None:
            writer.stop()
            partial.unlink(missing_ok=True)
        raise UserError(str(exc).splitlines()[0]) from None
    emulator.stats = trip_wait_stats()
    per_class, outcomes_all, agree_n, agree_eq, mismatched = {}, [], 0, 0, []
    wall = 0.0
    sim_s = 0.0
    done = False
    try:
        for cname in classes:
            scen, _, s = ev.table_draw(plant, cname, ecfg.episodes_per_class, seed)
            n = len(scen)
            with tqdm(total=n, desc=f"emulate {cname}", disable=not progress, leave=False) as bar:
                t_wall = time.perf_counter()
                outs = emulator.run(scen, lambda b, s=s: ev.episode_noise(plant, s, [b]), range(n), bar.update)
                wall += time.perf_counter() - t_wall
            sim_s += sum(o.steps for o in outs) * setup.dt_s
            entry = _outcome_stats(plant, outs)
            if not injects:       # the same episodes in the evaluation's simulator: rl_int8's trips
                res = ev._batched(plant, bank, scen, ecfg, s)
                emu_trips = np.stack([o.trip_step for o in outs])
                eq = (emu_trips == res.record.trip_step).all(axis=1)
                agree_n += n
                agree_eq += int(eq.sum())
                mismatched += [{"class": cname, "episode": int(b), "emulator": emu_trips[b].tolist(),
                                "rl_int8": res.record.trip_step[b].tolist()} for b in np.flatnonzero(~eq)[:10]]
                entry = {**ev._rate(episode_failed(res.kinds)), "kinds": ev.kind_counts(res.kinds), **entry}
            else:
                entry["n"] = n
            per_class[cname] = entry
            outcomes_all += outs
        if keep is not None:
            keep += outcomes_all
        done = True
    finally:
        emulator.close()
        if writer is not None:
            writer.stop()
            if not done:        # a failed run leaves no log behind
                partial.unlink(missing_ok=True)
    if partial is not None:
        partial.replace(log_path)
    own_times = [EpisodeTimes(o.episode, o.owner, o.t_inception_s, o.trip_frame_s, o.status_open_s)
                 for o in outcomes_all]
    resp = response_ms(own_times, setup.parents)
    stats = emulator.stats
    if plots:
        from nestrelay.report import plot_bus_response

        plot_bus_response(resp, out / "bus_response_times.png")
    totals = {k: sum(c[k] for c in per_class.values()) for k in
              ("faults", "faults_cleared", "cleared_primary", "cleared_backup", "uncleared", "faults_beyond_protection",
               "spurious_trips", "unauthorized_breaker_operations")}
    clearing = [x for c in per_class.values() for x in c.pop("clearing_s")]
    rejected = {k: sum(b.rejected[k] for b in emulator.breakers) for k in ("mac", "replay", "stale", "malformed")}
    injected = None
    if injects:
        injected = {"kinds": [str(i) for i in injects], **totals,
                    "clearing_time_ms": stats_ms(np.asarray(clearing) * 1e3), "rejected": rejected,
                    "uncleared_episodes": [{"class": c, "episode": e} for c, d in per_class.items()
                                           for e in d["uncleared_episodes"]][:LISTED_EPISODES],
                    "trip_frame_latency_ms": stats_ms(np.asarray(stats.trip_latency_s) * 1e3),
                    "silent_detected": {"by_breaker": sum(b.watch.detected for b in emulator.breakers),
                                        "by_upstream_relay": sum(w.detected for r in emulator.relays
                                                                 for w in r.watches)},
                    "missed_heartbeats": {"by_breaker": sum(b.watch.missed for b in emulator.breakers),
                                          "by_upstream_relay": sum(w.missed for r in emulator.relays
                                                                   for w in r.watches)},
                    "lost_frames": stats.lost, "corrupted_frames": stats.corrupted}
        if InjectKind.FLOOD in kinds:
            injected["trip_frame_delay_ms"] = stats_ms(np.asarray(stats.trip_wait_s) * 1e3)
    span = max(emulator.t_s, 1e-9)
    result = {
        "episodes": len(outcomes_all), **totals,
        "classes": per_class,
        "realtime_factor": round(sim_s / wall, 2) if wall > 0 else None,
        "simulated_s": round(sim_s, 3), "wall_s": round(wall, 3),
        "response_time_ms": {role: {**stats_ms(resp[role]["trip_frame"]),
                                    "to_breaker_open": stats_ms(resp[role]["breaker_open"])} for role in resp},
        "agreement": ({"episodes_compared": agree_n, "episodes_equal": agree_eq, "mismatched": mismatched}
                      if not injects else None),
        "can": {"frames": stats.frames, "bus_load": round(stats.busy_s / span, 6), "lost": stats.lost,
                "corrupted": stats.corrupted, "bitrate": emu.bitrate,
                "frame_latency_ms": {k: stats_ms(np.asarray(v) * 1e3) for k, v in sorted(stats.latency_s.items())},
                "rejected": rejected},
        "injected": injected,
        "plots": ["bus_response_times.png"] if plots else [],
        "bus": bus_kind.value, "channel": emulator.channel, "clock": clock_kind.value,
        "deadline_misses": emulator.deadline_misses, "seed": seed, "config": config.path,
        "config_sha256": config.sha256, "keys": str(keys_file),
    }
    if log_path is not None:
        result["log"] = str(log_path)
        with can.LogReader(str(log_path)) as reader:
            from_log = response_ms(times_from_log(reader, len(names), keys, emu.freshness_window_ms / 1e3),
                                   setup.parents)
        result["log_agrees"] = all(
            np.allclose(from_log[r][k], resp[r][k], rtol=0, atol=2e-3) and len(from_log[r][k]) == len(resp[r][k])
            for r in resp for k in ("trip_frame", "breaker_open"))
    return result


CAMPAIGN_CLASSES = ("local_fault", "backup")     # the classes with a fault inside the section to clear


def run_campaign(config, policies_dir: Path, out: Path, injections, episodes: int, progress: bool = True,
                 loaded: Loaded | None = None, classes=CAMPAIGN_CLASSES) -> dict:
    """One emulator run per injection (an ``--inject`` text) on the same ``episodes`` per class of
    ``classes``: the report's ``injection_campaign`` (one row per injection, its ``emulator.injected``
    counts). Every fault of a row is counted once: ``faults == cleared_primary + cleared_backup +
    uncleared + faults_beyond_protection``."""
    loaded = loaded or load_policies_for_emulation(config, policies_dir)
    rows = []
    for text in injections:
        res = run_emulation(config, policies_dir, out, classes, episodes, progress=progress, inject=(text,),
                            loaded=loaded, plots=False)
        rows.append({"inject": text, "episodes": res["episodes"], "wall_s": res["wall_s"],
                     **{k: v for k, v in res["injected"].items() if k != "kinds"}})
    return {"classes": list(classes), "episodes_per_class": int(episodes),
            "seed": int(config.data["nested"]["seed"]) + 100, "rows": rows}
