"""Evaluation: the paper's Table V, robustness to load growth, response times and security.

Every method runs through the same sampled episodes (same seeds), the same plant, front end,
breakers and failure rules (trainer/sim.py, trainer/failures.py). Methods are *banks* that decide,
per step, for all relays of B episodes at once:

* ``RLBank``: greedy float policies (Q network on the normalized observation; a quantization-aware
  network, ``[dqn] qat``, runs its fake-quantized forward pass, the policy it was trained as).
* ``FirmwareBank``: the int8 C firmware policies through cffi (``rl_int8``), given as callables.
* ``ThresholdBank``: the paper's pickup threshold with definite-time coordination.
* ``InverseTimeBank``: IEEE C37.112 very inverse, coordinated.

Each episode runs to ``horizon_cycles`` (long enough for inverse time), or ends once it is settled:
its fault cleared ``settle_cycles`` ago (a cleared fault leaves nothing to protect; later false
trips would have shown within the settle window); episodes that need no trip run to the horizon.
An episode's waveform noise comes from its own stream, seeded by the draw's seed and the episode's
index in the draw (``EpisodeNoise``), so an episode's outcome does not depend on the batch it runs
in: ``cfg.batch`` only sets how many run in lockstep, and the emulator (``nestrelay emulate``), which
runs episodes one at a time, sees the same samples.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from emulator.plant.scenarios import EvalClass, Scenarios, mean_trend_range, peak_trend_range
from emulator.plant.types import FaultType
from emulator.plant.waveforms import EpisodeNoise
from trainer import baselines as bl
from trainer.failures import EpisodeRecord, Failure, classify, episode_failed, wilson_interval
from trainer.setup import Setup
from trainer.sim import FeederSim

CLASSES = {"local_fault": EvalClass.LOCAL_FAULT, "backup": EvalClass.BACKUP,
           "remote_fault": EvalClass.REMOTE_FAULT, "no_fault": EvalClass.NO_FAULT}


@dataclass(frozen=True)
class EvalConfig:
    episodes_per_class: int = 5000
    horizon_cycles: float = 120.0
    robustness_pct: tuple = (0, 3, 6, 9, 12, 15)
    security_hours: float = 1.0
    pdf_episodes: int = 500
    settle_cycles: float = 3.0
    batch: int = 1000
    drift_every_cycles: float = 30.0     # security run: load re-drawn every this many cycles
    drift_step: float = 0.01             # random-walk step of the trend and of each local multiplier
    security_segment_s: float = 20.0     # security run: parallel segments of this length

    @classmethod
    def from_dict(cls, d: dict) -> EvalConfig:
        d = dict(d)
        if "robustness_pct" in d:
            d["robustness_pct"] = tuple(d["robustness_pct"])
        cfg = cls(**d)
        if cfg.episodes_per_class < 1 or cfg.horizon_cycles <= 0 or cfg.batch < 1:
            raise ValueError("evaluation: episodes_per_class, horizon_cycles and batch must be > 0")
        if cfg.security_hours < 0 or cfg.pdf_episodes < 10 or cfg.security_segment_s <= 0:
            raise ValueError("evaluation: security_hours must be >= 0, pdf_episodes >= 10 and security_segment_s > 0")
        return cfg


# ------------------------------------------------------------------------------------------ banks
class CallableBank:
    """Policies as callables ``obs (B, 26) float32 -> actions (B,)`` (e.g. the C firmware via cffi);
    relays without a policy hold (null action)."""

    def __init__(self, plant: Setup, policies: dict[str, Callable]):
        self.names = plant.section.names
        self.policies = policies

    def reset(self, B: int) -> None:
        pass

    def decide(self, sim: FeederSim):
        acts = np.zeros((sim.B, sim.R), dtype=np.int64)
        for relay, pol in self.policies.items():
            acts[:, self.names.index(relay)] = pol(np.ascontiguousarray(sim.obs[:, self.names.index(relay)]))
        return acts, None


def greedy_policy(net, normalizer) -> Callable:
    """The greedy action of a Q network (its own forward pass: fake-quantized with QAT) on the
    normalized observation."""
    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return net(torch.from_numpy(normalizer.apply(obs))).argmax(dim=1).numpy()

    return act


class RLBank(CallableBank):
    """Greedy float policies: ``policies[relay] = (QNetwork, ObsNormalizer)``; missing relays hold."""

    def __init__(self, plant: Setup, policies: dict):
        super().__init__(plant, {r: greedy_policy(net, norm) for r, (net, norm) in policies.items()})


def _max_phase_current_a(plant: Setup, sim: FeederSim) -> np.ndarray:
    """Largest phase current (B, R) in A from the front-end magnitudes."""
    return sim.mag[:, :, :3].max(axis=2) * plant.calibration.i_nom_a[None, :]


class ThresholdBank:
    def __init__(self, plant: Setup, pickups_a: np.ndarray, delay_steps: np.ndarray):
        self.plant, self.pickups, self.delay = plant, pickups_a, delay_steps

    def reset(self, B: int) -> None:
        self.elem = bl.DefiniteTimeBank(self.pickups, self.delay, B)

    def decide(self, sim: FeederSim):
        return None, self.elem.step(_max_phase_current_a(self.plant, sim))


class InverseTimeRelays:
    def __init__(self, plant: Setup, pickups_a: np.ndarray, td: np.ndarray, cfg: bl.BaselineConfig):
        self.plant, self.pickups, self.td, self.cfg = plant, pickups_a, td, cfg
        self.dt = 1.0 / (plant.samples_per_cycle * plant.f_hz)

    def reset(self, B: int) -> None:
        self.elem = bl.InverseTimeBank(self.pickups, self.td, self.dt, self.cfg, B)

    def decide(self, sim: FeederSim):
        return None, self.elem.step(_max_phase_current_a(self.plant, sim))


# ---------------------------------------------------------------------------------------- running
@dataclass
class RunResult:
    record: EpisodeRecord
    kinds: np.ndarray        # (B, R) Failure values
    open_step: np.ndarray    # (B, R)
    steps: int
    backstop_tripped: np.ndarray   # (B, R) bool: the relay's trip was its step backstop's (section 4a)


def run_episodes(plant: Setup, bank, scen: Scenarios, horizon_steps: int, settle_steps: int,
                 noise_seed: int, ids: np.ndarray | None = None) -> RunResult:
    """Run the episodes of ``scen`` with ``bank`` deciding for every relay. Episode ``b``'s noise is
    stream ``ids[b]`` (default ``0 .. B-1``) of ``noise_seed``; each episode ends as the module says."""
    sim = FeederSim(plant, horizon_steps, np.random.default_rng(noise_seed))
    B = len(scen)
    ids = np.arange(B) if ids is None else np.asarray(ids)
    sim.reset(scen, episode_noise(plant, noise_seed, ids))
    bank.reset(B)
    full = (scen.faults.kind == 0) | (scen.owner < 0)   # nothing to clear: run to the horizon
    n = 0
    for n in range(horizon_steps):
        acts, trips = bank.decide(sim)
        sim.step(acts, trips)
        settled = ~full & (sim.cleared_step >= 0) & (n >= sim.cleared_step + settle_steps)
        sim.stop(settled)
        if n % 16 == 0 and settled.all():   # every episode has ended
            break
    rec = sim.record()
    return RunResult(rec, classify(rec), sim.open_step.copy(), n + 1, sim.backstop_tripped.copy())


def episode_noise(plant: Setup, seed: int, ids) -> EpisodeNoise:
    """The waveform noise of episodes ``ids`` of a draw with noise seed ``seed``: one stream per
    episode over every relay's six channels, from the pre-fault cycle (sample -N) on."""
    return EpisodeNoise(seed, ids, 6 * len(plant.section.names), first_sample=-plant.samples_per_cycle)


def batches(n: int, cfg: EvalConfig) -> list[np.ndarray]:
    """How the evaluation splits ``n`` episodes into lockstep batches of ``cfg.batch`` (episode indices)."""
    return [np.arange(i, min(i + cfg.batch, n)) for i in range(0, n, cfg.batch)]


def even_split(n: int, parts: int) -> list[int]:
    """``n`` split into ``parts`` counts differing by at most one, the larger first."""
    return [n // parts + (1 if k < n % parts else 0) for k in range(parts)]


def run_batch(plant: Setup, bank, scen: Scenarios, idx: np.ndarray, cfg: EvalConfig, seed: int) -> RunResult:
    """Episodes ``idx`` of the draw ``scen`` (noise seed ``seed``) in one lockstep batch."""
    spc = plant.samples_per_cycle
    horizon = int(round(cfg.horizon_cycles * spc))
    settle = int(round(cfg.settle_cycles * spc))
    return run_episodes(plant, bank, scen.subset(idx), horizon, settle, seed, idx)


def concat_results(parts: list[RunResult]) -> RunResult:
    """The batches of one draw as one result, in order."""
    cat = lambda f: np.concatenate([getattr(p.record, f) for p in parts])  # noqa: E731
    rec = EpisodeRecord(**{f: cat(f) for f in EpisodeRecord.__dataclass_fields__})
    return RunResult(rec, np.concatenate([p.kinds for p in parts]),
                     np.concatenate([p.open_step for p in parts]), max(p.steps for p in parts),
                     np.concatenate([p.backstop_tripped for p in parts]))


def _batched(plant, bank, scen, cfg: EvalConfig, seed: int) -> RunResult:
    return concat_results([run_batch(plant, bank, scen, idx, cfg, seed) for idx in batches(len(scen), cfg)])


@dataclass(frozen=True)
class Job:
    """One independent run of an evaluation: bank ``method`` on the draw ``scen``, noise seed ``seed``."""
    method: str
    scen: Scenarios
    seed: int


class SerialRunner:
    """Runs an evaluation's jobs one after another in this process. A runner is what the evaluation's
    functions hand their independent runs to: ``episodes(jobs, desc)`` returns each job's
    ``RunResult`` in order, ``security(methods, seed, hours, desc)`` each method's ``security_run``.
    ``nestrelay.pipeline.RayRunner`` is the other one, with the same results."""

    def __init__(self, plant: Setup, banks: dict, cfg: EvalConfig, progress: bool = True):
        self.plant, self.banks, self.cfg, self.progress = plant, banks, cfg, progress

    def episodes(self, jobs: list[Job], desc: str) -> list[RunResult]:
        return [_batched(self.plant, self.banks[j.method], j.scen, self.cfg, j.seed)
                for j in tqdm(jobs, desc=desc, disable=not self.progress, leave=False)]

    def security(self, methods: list[str], seed: int, hours: float, desc: str) -> dict:
        return {m: security_run(self.plant, self.banks[m], self.cfg, seed, hours)
                for m in tqdm(methods, desc=desc, disable=not self.progress, leave=False)}


def class_scenarios(plant: Setup, cls: EvalClass, n: int, seed: int,
                    trend_range=None) -> tuple[Scenarios, np.ndarray]:
    """``n`` episodes of a class spread evenly over the relays that have it; (scenarios, relay index)."""
    names = plant.section.names
    relays = [r for r in names if cls is not EvalClass.BACKUP or plant.section.relays[r].children]
    rng = np.random.default_rng(seed)
    parts, who = [], []
    for relay, m in zip(relays, even_split(n, len(relays)), strict=True):
        parts.append(plant.sampler.sample(rng, m, cls=cls, relay=relay, trend_range=trend_range))
        who.append(np.full(m, names.index(relay)))
    return Scenarios.concat(parts), np.concatenate(who)


# ------------------------------------------------------------------------------------ settings
def current_study(plant: Setup, n: int, seed: int) -> dict:
    """Pre-fault and post-fault largest phase currents (A) per relay from ``n`` local-fault episodes
    each (the paper's pdfs of Fig. 3d): the steady values the front end settles to."""
    out = {}
    rng = np.random.default_rng(seed)
    names = plant.section.names
    R = len(names)
    for r, relay in enumerate(names):
        scen = plant.sampler.sample(rng, n, cls=EvalClass.LOCAL_FAULT, relay=relay)
        zeros = np.zeros((n, R), bool)
        pre = plant.solver.solve(scen.load_mult, scen.trend, None, zeros)
        post = plant.solver.solve(scen.load_mult, scen.trend, scen.faults, zeros)
        out[relay] = {"pre_a": np.abs(pre.i_a[:, r]).max(axis=1), "post_a": np.abs(post.i_a[:, r]).max(axis=1)}
    return out


def threshold_settings(plant: Setup, study: dict, bcfg: bl.BaselineConfig) -> tuple[np.ndarray, np.ndarray]:
    names = plant.section.names
    pick = np.array([bl.crossing_pickup(study[r]["pre_a"], study[r]["post_a"]) for r in names])
    delay = np.array([int(round(plant.section.relays[r].height * bcfg.threshold_delay_cycles
                                * plant.samples_per_cycle)) for r in names])
    return pick, delay


RF_STUDY_OHM = (0.0, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0)
LINE_FRACTIONS = (0.02, 0.25, 0.5, 0.75, 0.98)


def zone_fault_study(plant: Setup, relay: str) -> tuple:
    """The fault study of one primary zone: every bus of the zone and points along its lines, every
    fault type the point allows, Rf over ``RF_STUDY_OHM``, at the lightest and the heaviest load.
    Returns (FaultBatch, load_mult (n, n_loads), trend (n,))."""
    from emulator.plant.types import FaultBatch, FaultType

    sc = plant.scenario
    bus_idx = {b: i for i, b in enumerate(plant.feeder.bus_names)}
    line_idx = {n: i for i, n in enumerate(plant.feeder.line_names)}
    rows = []
    for kind, name in plant.sampler.pool_for(EvalClass.LOCAL_FAULT, relay):
        if kind == "bus":
            phases, places = plant.feeder.bus(name).phases, [(1, bus_idx[name], 0.0)]
        else:
            phases = plant.feeder.lines[name].phases
            places = [(2, line_idx[name], f) for f in LINE_FRACTIONS]
        types = [t for t in sc.fault_types if FaultType(t).allowed_on(tuple(phases))]
        rows += [(k, w, f, int(t), rf) for k, w, f in places for t in types for rf in RF_STUDY_OHM]
    a = np.array(rows, dtype=float)
    n = len(a)
    fb = FaultBatch(np.tile(a[:, 0].astype(np.int8), 2), np.tile(a[:, 1].astype(np.int64), 2), np.tile(a[:, 2], 2),
                    np.tile(a[:, 3].astype(np.int8), 2), np.tile(a[:, 4], 2))
    levels = np.repeat([sc.trend_range[0] * sc.local_range[0], sc.trend_range[1] * sc.local_range[1]], n)
    trend = np.repeat([sc.trend_range[0], sc.trend_range[1]], n)
    return fb, np.repeat(levels[:, None], len(plant.feeder.loads), axis=1), trend


def inverse_time_settings(plant: Setup, bcfg: bl.BaselineConfig) -> tuple[np.ndarray, np.ndarray]:
    """Pickups from the load study (``pickup_margin`` over the largest load current at the heaviest
    load), time dials coordinated on each primary zone's fault study (``zone_fault_study``): every
    relay's current for the same faults."""
    names = plant.section.names
    R = len(names)
    heaviest = plant.scenario.trend_range[1] * plant.scenario.local_range[1]   # every load at its top
    peak = plant.solver.solve(np.full((1, len(plant.feeder.loads)), heaviest),
                              np.array([plant.scenario.trend_range[1]]), None, np.zeros((1, R), bool))
    i_load_max = np.abs(peak.i_a[0]).max(axis=1)
    pick = bcfg.pickup_margin * i_load_max
    currents = {}
    for relay in names:
        fb, lm, trend = zone_fault_study(plant, relay)
        ph = plant.solver.solve(lm, trend, fb, np.zeros((len(fb), R), bool))
        i = np.abs(ph.i_a).max(axis=2)
        currents[relay] = {r: i[:, k] for k, r in enumerate(names)}
    parent = {r: plant.section.relays[r].parent for r in names}
    td = bl.coordinate_time_dials(dict(zip(names, pick, strict=True)), parent, plant.section.order,
                                  currents, bcfg)
    return pick, np.array([td[r] for r in names])


# ------------------------------------------------------------------------------------- metrics
def _rate(failed: np.ndarray) -> dict:
    n = int(failed.size)
    k = int(failed.sum())
    lo, hi = wilson_interval(k, n)
    return {"rate": k / n if n else 0.0, "ci": [round(lo, 6), round(hi, 6)], "n": n, "failures": k}


def kind_counts(kinds: np.ndarray, names: list[str] | None = None) -> dict:
    """How often each failure kind occurs in ``kinds`` (B, R): ``{kind: n}``, or with the relays'
    ``names`` ``{"R1 FP_NO_FAULT": n}`` per relay and kind (relays in section order)."""
    if names is None:
        bad = kinds[kinds != Failure.OK]
        return {Failure(k).name: int((bad == k).sum()) for k in np.unique(bad)}
    return {f"{relay} {name}": n for q, relay in enumerate(names) for name, n in kind_counts(kinds[:, q]).items()}


def fault_at(plant: Setup, scen: Scenarios, b: int) -> str:
    """Where episode ``b``'s fault sits: ``"bus 838"``, ``"line L30 at 0.42"`` or ``"none"``."""
    f = scen.faults
    kind = int(f.kind[b])
    if kind == 0:
        return "none"
    if kind == 1:
        return f"bus {plant.sampler.bus_names[int(f.where[b])]}"
    if kind == 2:
        return f"line {plant.sampler.line_names[int(f.where[b])]} at {float(f.fraction[b]):.2f}"
    raise ValueError(f"fault kind {kind} of episode {b} is none of 0 (none), 1 (bus), 2 (line)")


def episode_row(plant: Setup, scen: Scenarios, res: RunResult, b: int) -> dict:
    """Episode ``b`` of a run: its failures by relay, its fault and every relay's trip step (-1: none)."""
    names = plant.section.names
    return {"episode": int(b),
            "failures": {names[r]: Failure(int(res.kinds[b, r])).name for r in range(len(names)) if res.kinds[b, r]},
            "fault_at": fault_at(plant, scen, b), "fault_type": FaultType(int(scen.faults.ftype[b])).name,
            "rf_ohm": round(float(scen.faults.rf_ohm[b]), 2), "fault_step": int(res.record.fault_step[b]),
            "trip_step": res.record.trip_step[b].tolist()}


def table_draw(plant: Setup, cname: str, n: int, seed: int) -> tuple[Scenarios, np.ndarray, int]:
    """Table V's ``n`` episodes of class ``cname`` drawn and run with evaluation seed ``seed``:
    (scenarios, relay due to trip, the class's seed: ``seed`` + 1000 per class in ``CLASSES`` order)."""
    if cname not in CLASSES:
        raise ValueError(f"unknown class {cname!r} (expected one of {', '.join(CLASSES)})")
    s = seed + 1000 * list(CLASSES).index(cname)
    scen, who = class_scenarios(plant, CLASSES[cname], n, s)
    return scen, who, s


def failure_rates(plant: Setup, banks: dict, cfg: EvalConfig, seed: int, progress: bool = True,
                  keep: dict | None = None, listed: int = 20, runner=None) -> dict:
    """Table V: ``{class: {method: {rate, ci, n, per_relay, kinds, backstop_trips, listed}}}`` on
    identical episodes; ``listed``: the first ``listed`` failed episodes (``episode_row``, with the
    relay due to trip), whose index ``nestrelay diagnose --table --trace`` replays. ``runner``: where
    the runs go (default: a ``SerialRunner`` over ``banks``)."""
    runner = runner or SerialRunner(plant, banks, cfg, progress)
    names = plant.section.names
    draws = {cname: table_draw(plant, cname, cfg.episodes_per_class, seed) for cname in CLASSES}
    results = iter(runner.episodes([Job(m, scen, s) for scen, _, s in draws.values() for m in banks], "evaluate"))
    out = {}
    for cname, (scen, who, _) in draws.items():
        out[cname] = {}
        for method in banks:
            res = next(results)
            failed = episode_failed(res.kinds)
            entry = _rate(failed)
            entry["per_relay"] = {names[r]: round(float(failed[who == r].mean()), 6)
                                  for r in range(len(names)) if (who == r).any()}
            entry["kinds"] = kind_counts(res.kinds)
            entry["backstop_trips"] = int(res.backstop_tripped.any(axis=1).sum())   # episodes (section 4a)
            entry["listed"] = [{**episode_row(plant, scen, res, b), "relay": names[who[b]]}
                               for b in np.flatnonzero(failed)[:listed]]
            out[cname][method] = entry
            if keep is not None:
                keep[(cname, method)] = (scen, who, res)
    return out


def level_floor(plant: Setup, kept: dict, over: float, peak_pu: np.ndarray) -> dict:
    """The faults no overcurrent element sees by its current's level once it rides through a load
    ``over`` (0.15: +15%, the robustness sweep's top) above the training's peak. For the classes with a
    relay due to trip (local fault, backup), from the episodes ``failure_rates`` kept: the share whose
    steady fault current at that relay (``who``; every breaker closed) is below ``1 + over`` times its
    normal-operation peak ``peak_pu`` ((R,), pu of the relay's nominal current;
    ``trainer.teacher.normal_peak_pu``). A floor under any such relay's failure rate, not a result."""
    names = plant.section.names
    out: dict = {"over_pct": round(100 * over, 6)}
    for cname in ("local_fault", "backup"):
        entry = next((v for (c, _), v in kept.items() if c == cname), None)
        if entry is None:
            continue
        scen, who, _ = entry
        post = plant.solver.solve(scen.load_mult, scen.trend, scen.faults, np.zeros((len(scen), len(names)), bool))
        i_a = np.abs(post.i_a).max(axis=2)[np.arange(len(scen)), who]
        below = i_a < (1 + over) * np.asarray(peak_pu)[who] * plant.calibration.i_nom_a[who]
        out[cname] = {**_rate(below), "per_relay": {names[r]: round(float(below[who == r].mean()), 6)
                                                    for r in np.unique(who)}}
    return out


def response_times(plant: Setup, kept: dict, methods: list[str]) -> tuple[dict, dict]:
    """Inception -> trip command and -> breaker open (ms), by role, from the local-fault (primary)
    and backup-class episodes, overall and ``per_relay`` (the relay due to trip: the zone's owner,
    or the backup). Returns (statistics, the trip-time samples for histograms)."""
    dt_ms = 1000.0 / (plant.samples_per_cycle * plant.f_hz)
    names = plant.section.names
    out, samples = {}, {}
    for method in methods:
        out[method], samples[method] = {}, {}
        for role, cname in (("primary", "local_fault"), ("backup", "backup")):
            scen, who, res = kept[(cname, method)]
            rows = np.arange(len(who))
            trip = res.record.trip_step[rows, who]
            opened = res.open_step[rows, who]
            f = res.record.fault_step
            ok = (trip >= f) & (f >= 0)
            t_trip = (trip[ok] - f[ok] + 1) * dt_ms
            ok_open = ok & (opened >= 0)
            t_open = (opened[ok_open] - f[ok_open] + 1) * dt_ms
            out[method][role] = {**_stats(t_trip), "to_breaker_open": _stats(t_open),
                                 "per_relay": {names[r]: _stats(t_trip[who[ok] == r]) for r in np.unique(who)}}
            samples[method][role] = t_trip
    return out, samples


def _stats(x: np.ndarray) -> dict:
    if x.size == 0:
        return {"median": None, "p95": None, "max": None, "n": 0}
    return {"median": round(float(np.median(x)), 3), "p95": round(float(np.percentile(x, 95)), 3),
            "max": round(float(x.max()), 3), "n": int(x.size)}


def _depth(section, relay: str) -> int:
    """The relays above ``relay`` in the relay tree."""
    depth = 0
    while (relay := section.relays[relay].parent) is not None:
        depth += 1
    return depth


def feeder_end_relay(section) -> str:
    """The relay farthest downstream: the leaf with the most relays above it (the first name on a tie)."""
    return min(section.names, key=lambda r: (-_depth(section, r), r))


def most_upstream_relay(section) -> str:
    """The relay nearest the source (the first name on a tie)."""
    return min(section.names, key=lambda r: (_depth(section, r), r))


def robustness(plant: Setup, banks: dict, cfg: EvalConfig, seed: int, relay: str | None = None,
               progress: bool = True, runner=None) -> dict:
    """Failure rate of ``relay``'s scenarios (None: the feeder-end relay, ``feeder_end_relay``; local
    fault, remote fault, no fault in equal parts) as the load grows past the training range: peak
    load (trend only at the top, widened by x%) and mean load (the whole range shifted up by x%),
    policies and settings untouched. Per point and method also which relay failed how (``kinds``:
    ``{"R1 FP_NO_FAULT": n}``, see ``kind_counts``)."""
    runner = runner or SerialRunner(plant, banks, cfg, progress)
    relay = feeder_end_relay(plant.section) if relay is None else relay
    n = max(30, cfg.episodes_per_class // 5)
    classes = [EvalClass.LOCAL_FAULT, EvalClass.REMOTE_FAULT, EvalClass.NO_FAULT]
    sweeps = {"peak_load": peak_trend_range, "mean_load": mean_trend_range}
    jobs = []
    for fn in sweeps.values():
        for x in cfg.robustness_pct:
            tr = fn(plant.scenario, float(x))
            rng = np.random.default_rng(seed + int(x))
            scen = Scenarios.concat([plant.sampler.sample(rng, n // 3, cls=c, relay=relay, trend_range=tr)
                                    for c in classes])
            jobs += [Job(m, scen, seed) for m in banks]
    results = iter(runner.episodes(jobs, "robustness"))
    out = {}
    for sweep in sweeps:
        res = {"increase_pct": list(cfg.robustness_pct), **{m: [] for m in banks}, "ci": {m: [] for m in banks},
               "kinds": {m: [] for m in banks}, "n": n}
        for _ in cfg.robustness_pct:
            for m in banks:
                kinds = next(results).kinds
                r = _rate(episode_failed(kinds))
                res[m].append(round(r["rate"], 6))
                res["ci"][m].append(r["ci"])
                res["kinds"][m].append(kind_counts(kinds, plant.section.names))
        out[sweep] = res
    return out


def security(plant: Setup, banks: dict, cfg: EvalConfig, seed: int, hours: float,
             progress: bool = True, runner=None) -> dict:
    """False trips per hour of normal operation, every method on the same hours (``security_run``)."""
    runner = runner or SerialRunner(plant, banks, cfg, progress)
    return runner.security(list(banks), seed, hours, "security")


def security_run(plant: Setup, bank, cfg: EvalConfig, seed: int, hours: float) -> dict:
    """False trips of one bank in ``hours`` of simulated normal operation, split over parallel
    segments, load drifting (a bounded random walk of the trend and the local multipliers, re-drawn
    every ``drift_every_cycles``) within the training range, noise on."""
    spc = plant.samples_per_cycle
    seg_s = cfg.security_segment_s
    n_seg = max(1, int(np.ceil(hours * 3600.0 / seg_s)))
    steps = int(seg_s * plant.f_hz * spc)
    every = int(cfg.drift_every_cycles * spc)
    lo, hi = plant.scenario.trend_range
    llo, lhi = plant.scenario.local_range
    scen = plant.sampler.sample(np.random.default_rng(seed), n_seg, cls=EvalClass.NO_FAULT)
    sim = FeederSim(plant, steps, np.random.default_rng(seed + 1))
    sim.reset(scen, episode_noise(plant, seed + 1, np.arange(n_seg)))
    bank.reset(n_seg)
    trend = scen.trend.copy()
    local = scen.load_mult / trend[:, None]
    drng = np.random.default_rng(seed + 2)
    for n in range(steps):
        acts, trips = bank.decide(sim)
        sim.step(acts, trips)
        if (n + 1) % every == 0:
            trend = np.clip(trend + cfg.drift_step * drng.standard_normal(n_seg), lo, hi)
            local = np.clip(local + cfg.drift_step * drng.standard_normal(local.shape), llo, lhi)
            sim.update_loads(trend[:, None] * local, trend)
    trips = int((sim.trip_step >= 0).sum())
    sim_hours = n_seg * seg_s / 3600.0
    return {"false_trips_per_hour": round(trips / sim_hours, 4), "false_trips": trips,
            "hours": round(sim_hours, 4), "segments": n_seg, "segment_s": seg_s}
