"""The training set-up over the plant: feeder, solver, relay section, scenario sampler, the relays'
configs and calibration (``Setup``). The plant itself is emulator/plant/.

``build_setup(config)`` assembles everything from a validated config (nestrelay/config.py). The
calibration follows docs/relay_agent.md section 6: per relay, the nominal voltage of its bus, its
base-case load current, ADC full scales that keep the largest bolted fault current on scale, and, from
a run of normal operation (``normal_currents_pu``), the largest phase current, which sets the relay
rules' levels (section 4a), and the change per sample, which sets the teacher's arming rise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emulator.plant.feeder import Feeder
from emulator.plant.scenarios import EvalClass, ScenarioConfig, ScenarioSampler
from emulator.plant.section import RelaySection, derive_section
from emulator.plant.solver import PlantSolver
from emulator.plant.types import FaultBatch, FaultType
from emulator.plant.waveforms import WaveformConfig, current_full_scale, voltage_full_scale
from trainer.agent import AgentConfig
from trainer.frontend import k_channel
from trainer.rewards import RewardConfig
from trainer.sim import FeederSim
from trainer.teacher import TeacherConfig


@dataclass(frozen=True)
class Calibration:
    """Per relay (rows in ``section.names`` order) and channel (i_a i_b i_c v_a v_b v_c)."""

    v_nom_v: np.ndarray        # (R,) bus nominal phase-to-neutral voltage, RMS
    i_nom_a: np.ndarray        # (R,) largest base-case load current, RMS
    i_max_a: np.ndarray        # (R,) largest bolted fault current at maximum load, RMS
    present: np.ndarray        # (R, 6) bool: the relay's line has this phase
    full_scale: np.ndarray     # (R, 6) peak ADC full scale (0 = absent channel)
    nominal: np.ndarray        # (R, 6) RMS nominal per channel (per-unit base)
    k_ch: np.ndarray           # (R, 6) float64 DFT magnitude -> per unit (0 = absent)
    i_peak_pu: np.ndarray      # (R,) largest phase-current magnitude (pu) of normal operation
    sup_pu: np.ndarray         # (R,) float32 supervision level supervision_mult * i_peak_pu (0: off)
    il_pu: np.ndarray          # (R,) float32 reset interlock level reset_interlock_mult * i_peak_pu (0: off)
    bs_pu: np.ndarray          # (R,) float32 step backstop level backstop_level_mult * i_peak_pu (0: off)
    bs_delay_steps: np.ndarray  # (R,) int64 step backstop delay (samples, graded by height)
    dr_rel: np.ndarray         # (R,) float32 decline reset ratio decline_reset_rel at its relays (0: off)
    mc_on: np.ndarray          # (R,) bool monotone countdown at the monotone_countdown_relays
    i_step_pu: np.ndarray      # (R,) 99.9th percentile of a phase current's change per sample (pu), normal operation

    def as_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k)).tolist() for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class NormalRun:
    """The calibration's normal-operation run (config ``[calibration]``): ``episodes`` no-fault
    episodes of ``samples`` samples over the scenario's load range, noise on, drawn with ``seed``. It
    sets each relay's peak current (``Calibration.i_peak_pu``) and the teacher's noise level."""

    episodes: int
    seed: int
    samples: int

    @classmethod
    def from_dict(cls, d: dict, samples_per_cycle: int) -> NormalRun:
        run = cls(d["normal_episodes"], d["normal_seed"], d["normal_samples"])
        if run.episodes < 1 or run.seed < 0:
            raise ValueError(f"calibration: normal_episodes must be >= 1 and normal_seed >= 0, got "
                             f"{run.episodes} and {run.seed}")
        if run.samples <= samples_per_cycle:
            raise ValueError(f"calibration: normal_samples must exceed a cycle ({samples_per_cycle} samples: the "
                             f"DFT's fill is skipped), got {run.samples}")
        return run


@dataclass
class Setup:
    feeder: Feeder
    solver: PlantSolver
    section: RelaySection
    sampler: ScenarioSampler
    scenario: ScenarioConfig
    waveform: WaveformConfig
    agent: AgentConfig
    reward: RewardConfig
    samples_per_cycle: int
    f_hz: float
    episode_steps: int
    calibration: Calibration
    relay_lines: dict[str, str]
    normal: NormalRun
    teacher: TeacherConfig

    def relay_calibration(self, relay: str) -> dict:
        r = self.section.names.index(relay)
        c = self.calibration
        return {"relay": relay, "line": self.relay_lines[relay], "bus": self.section.relays[relay].bus,
                "v_nom_v": float(c.v_nom_v[r]), "i_nom_a": float(c.i_nom_a[r]),
                "i_max_a": float(c.i_max_a[r]),
                "full_scale": c.full_scale[r].tolist(), "k_ch": c.k_ch[r].tolist(),
                "present": c.present[r].tolist(), "i_peak_pu": float(c.i_peak_pu[r]),
                "sup_pu": float(c.sup_pu[r]), "il_pu": float(c.il_pu[r]), "bs_pu": float(c.bs_pu[r]),
                "bs_delay_steps": int(c.bs_delay_steps[r]), "dr_rel": float(c.dr_rel[r]),
                "mc_on": bool(c.mc_on[r])}

    @property
    def observation_spec(self) -> dict:
        m = self.agent.history
        chans = ("i_a", "i_b", "i_c", "v_a", "v_b", "v_c")
        names = [f"{ch}[t-{m - 1 - k}]" for k in range(m) for ch in chans]
        return {"n_obs": self.agent.n_obs, "features": names + ["breaker_closed", "counter"],
                "units": "per unit of the relay's nominal (RMS, one-cycle DFT)",
                "samples_per_cycle": self.samples_per_cycle, "frequency_hz": self.f_hz,
                "history": m, "tick": self.agent.tick, "counter_max": self.agent.counter_max,
                "n_actions": self.agent.n_actions, "contract": "docs/relay_agent.md"}

    @property
    def feeder_hash(self) -> str:
        return self.feeder.sha256


def _bolted_faults(plant_feeder: Feeder, buses: list[str]) -> FaultBatch:
    """Rf = 0 faults of every type each bus allows."""
    kind, where, ftype = [], [], []
    for b in buses:
        ph = plant_feeder.bus(b).phases
        for t in FaultType:
            if t is not FaultType.NONE and t.allowed_on(ph):
                kind.append(1)
                where.append(plant_feeder.bus_names.index(plant_feeder.bus(b).name))
                ftype.append(int(t))
    n = len(kind)
    return FaultBatch(np.array(kind, np.int8), np.array(where, np.int64), np.zeros(n),
                      np.array(ftype, np.int8), np.zeros(n))


def calibrate(feeder: Feeder, solver: PlantSolver, section: RelaySection, scenario: ScenarioConfig,
              waveform: WaveformConfig, relay_lines: dict[str, str]) -> Calibration:
    names = section.names
    R = len(names)
    n_loads = len(feeder.loads)
    present = np.zeros((R, 6), dtype=bool)
    v_nom = np.zeros(R)
    for r, name in enumerate(names):
        rel = section.relays[name]
        for p in rel.phases:
            present[r, p - 1] = present[r, 3 + p - 1] = True
        v_nom[r] = feeder.bus(rel.bus).kv_base * 1000.0
    base = solver.solve(np.ones((1, n_loads)), np.ones(1), None, np.zeros((1, R), bool))
    i_nom = np.abs(base.i_a[0]).max(axis=1)
    # bolted faults at each relay's bus and at the far end of its line, at the largest sampled load
    ends = sorted({b for name in names for b in (section.relays[name].bus,
                                                   section.downstream[relay_lines[name]])})
    faults = _bolted_faults(feeder, ends)
    hi = scenario.trend_range[1] * scenario.local_range[1]
    B = len(faults)
    ph = solver.solve(np.full((B, n_loads), hi), np.full(B, scenario.trend_range[1]), faults,
                      np.zeros((B, R), bool))
    i_max = np.abs(ph.i_a).max(axis=(0, 2))
    fs = np.zeros((R, 6))
    fs[:, :3] = current_full_scale(waveform, i_max)[:, None]
    fs[:, 3:] = voltage_full_scale(waveform, v_nom)[:, None]
    fs = np.where(present, fs, 0.0)
    nominal = np.where(present, np.concatenate([np.repeat(i_nom[:, None], 3, 1),
                                                np.repeat(v_nom[:, None], 3, 1)], axis=1), 0.0)
    k = np.where(present, k_channel(np.where(present, fs, 1.0), np.where(present, nominal, 1.0),
                                    waveform.samples_per_cycle), 0.0)
    return Calibration(v_nom, i_nom, i_max, present, fs, nominal, k, np.zeros(R), np.zeros(R, np.float32),
                       np.zeros(R, np.float32), np.zeros(R, np.float32), np.ones(R, np.int64), np.zeros(R, np.float32),
                       np.zeros(R, bool), np.zeros(R))


def normal_currents_pu(plant: Setup, episodes: int | None = None) -> np.ndarray:
    """(T, B, R, 3) phase current magnitudes (pu) of the no-fault episodes of ``plant.normal`` (its
    episode count unless ``episodes`` is given)."""
    run = plant.normal
    rng = np.random.default_rng(run.seed)
    sim = FeederSim(plant, run.samples, rng)
    sim.reset(plant.sampler.sample(rng, run.episodes if episodes is None else episodes, cls=EvalClass.NO_FAULT))
    mags = []
    for _ in range(run.samples):
        sim.step()
        mags.append(sim.mag[:, :, :3].copy())             # (B, R, 3)
    return np.stack(mags)


def normal_step_pu(currents: np.ndarray) -> np.ndarray:
    """(R,) the 99.9th percentile of |i(n) - i(n-1)| (pu) over ``normal_currents_pu``: noise and ADC
    quantization, which the teacher's arming rise must clear."""
    d = np.abs(np.diff(currents, axis=0))                 # (T - 1, B, R, 3)
    out = np.empty(currents.shape[2])
    for r in range(len(out)):
        v = d[:, :, r][d[:, :, r] > 0]                    # absent phases are exactly 0
        out[r] = np.percentile(v, 99.9) if len(v) else 0.0
    return out


def normal_peak_pu(currents: np.ndarray, skip: int) -> np.ndarray:
    """(R,) the largest phase current magnitude (pu) of each relay over ``normal_currents_pu`` (the
    no-fault episodes span the scenario's load range), past the first ``skip`` samples (the DFT's
    first cycle)."""
    return currents[skip:].max(axis=(0, 1, 3))


def rules_calibration(plant: Setup) -> Calibration:
    """``plant.calibration`` with the normal-operation peak current (``normal_peak_pu`` of
    ``normal_currents_pu``: the run of ``plant.normal``) and change per sample (``normal_step_pu``),
    the supervision level
    ``float32(supervision_mult * i_peak_pu)`` (the multiple per relay from ``supervision_mult_relay``
    where it names the relay) and the reset interlock's
    ``float32(reset_interlock_mult * i_peak_pu)``, and the step backstop's
    ``float32(backstop_level_mult * i_peak_pu)`` at the ``backstop_relays`` (0 elsewhere, and everywhere
    while ``backstop_rise`` is 0) with its delay by the relay's height, and the decline reset's ratio
    ``decline_reset_rel`` at the ``decline_reset_relays`` and the monotone countdown at the
    ``monotone_countdown_relays`` (doc section 4a). The null action those episodes run is the same with
    or without any of them. ValueError names a supervision, backstop, decline reset or monotone countdown
    relay that is not in the section."""
    from dataclasses import replace

    agent, names = plant.agent, plant.section.names
    for key in ("supervision_mult_relay", "backstop_relays", "decline_reset_relays", "monotone_countdown_relays"):
        unknown = sorted(set(getattr(agent, key)) - set(names))
        if unknown:
            raise ValueError(f"[agent] {key} names {unknown[0]!r}, not a relay of the section ({', '.join(names)})")
    currents = normal_currents_pu(plant)
    peak = normal_peak_pu(currents, plant.samples_per_cycle).astype(np.float64)
    on = np.array([agent.backstop_rise > 0 and r in agent.backstop_relays for r in names])
    delay = np.array([agent.bs_delay_steps(plant.section.relays[r].height, plant.samples_per_cycle) for r in names])
    return replace(plant.calibration, i_peak_pu=peak, i_step_pu=normal_step_pu(currents),
                   sup_pu=(np.array([agent.supervision_mult_relay.get(r, agent.supervision_mult) for r in names])
                           * peak).astype(np.float32),
                   il_pu=(agent.reset_interlock_mult * peak).astype(np.float32),
                   bs_pu=np.where(on, agent.backstop_level_mult * peak, 0.0).astype(np.float32),
                   bs_delay_steps=delay.astype(np.int64),
                   dr_rel=np.array([agent.decline_reset_rel if r in agent.decline_reset_relays else 0.0
                                    for r in names], np.float32),
                   mc_on=np.array([r in agent.monotone_countdown_relays for r in names], bool))


def without_rules(plant: Setup) -> Setup:
    """``plant`` with its supervision, reset interlock and step backstop levels, its decline reset
    ratio and its monotone countdown at 0 (off; doc section 4a), everything else shared."""
    from dataclasses import replace

    cal = plant.calibration
    return replace(plant, calibration=replace(cal, sup_pu=np.zeros_like(cal.sup_pu), il_pu=np.zeros_like(cal.il_pu),
                                              bs_pu=np.zeros_like(cal.bs_pu), dr_rel=np.zeros_like(cal.dr_rel),
                                              mc_on=np.zeros_like(cal.mc_on)))


def build_setup(config) -> Setup:
    """Everything the trainer needs from a validated ``nestrelay.config.Config``."""
    from emulator.feeders import feeder_path

    d = config.data
    relay_lines = dict(d["feeder"]["relay_lines"])
    feeder = Feeder.from_dss(feeder_path(d["feeder"]["dss"]))
    solver = PlantSolver(feeder, relay_lines)
    section = derive_section(feeder.branches, feeder.source_bus, relay_lines,
                             {b.name: b.phases for b in feeder.buses})
    spc = int(d["sampling"]["samples_per_cycle"])
    steps = int(round(d["sampling"]["episode_cycles"] * spc))
    scenario = ScenarioConfig.from_dict(d["scenario"])
    waveform = WaveformConfig.from_dict(d["waveform"], d["sampling"])
    agent = AgentConfig.from_mapping(d["agent"])
    rewards = RewardConfig.from_mapping(d["reward"])
    sampler = ScenarioSampler(section, feeder.lines, feeder.bus_names,
                              {b.name: b.phases for b in feeder.buses}, len(feeder.loads), scenario, steps)
    cal = calibrate(feeder, solver, section, scenario, waveform, relay_lines)
    plant = Setup(feeder, solver, section, sampler, scenario, waveform, agent, rewards, spc,
                  float(d["sampling"]["frequency_hz"]), steps, cal, relay_lines,
                  NormalRun.from_dict(d["calibration"], spc), TeacherConfig.from_dict(d["teacher"]))
    plant.calibration = rules_calibration(plant)
    return plant
