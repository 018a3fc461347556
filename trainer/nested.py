"""Nested double-DQN training of the relay section (the paper's Algorithm 1), read top to bottom.

Stages follow the relay tree's post-order, leaves first (IEEE 34: R1 and R5, then R4, R2, R3). At a
stage, the relays being trained explore epsilon-greedily and learn; relays trained at earlier stages
act greedily with their learned policies and, with ``freeze_trained = false`` (the algorithm box),
keep learning too, while ``freeze_trained = true`` (the prose, our default) freezes them; relays not
yet trained take the null action 0 (countdown of an idle counter: they never trip). With
``untrained = "teacher"`` (beyond the paper) they act by the hand-written teacher instead
(trainer/teacher.py), so a learner meets upstream relays that clear faults: the dead line after an
upstream breaker opens, which idle upstream relays never show.

Relays of earlier stages that keep learning explore at ``eps_end``; the stage's learners follow the
exploration schedule.

Model selection (beyond the paper, ``candidates`` / ``select_every``): a stage trains ``candidates``
independent learners, stacked into one network per relay (trainer/dqn.py) over one simulation of
``candidates`` x ``parallel_envs`` episodes, each candidate on its own block of episodes (the relays of
earlier stages, the teacher for the untrained ones and its labels computed once over all blocks); every
``select_every`` episodes (from ``select_start`` on) and at the end the learners act greedily on
``select_episodes`` fixed validation episodes of the stage's mix (the candidates in one simulation of
copies of them, each on the same episodes and per-episode noise streams), and the network with the
lowest failure rate of those episodes (any relay failing; the later network on a tie, the first
candidate on a tie between candidates) is kept (``NestedResult.validation``). DQN's greedy policy
swings from one check to the next; the kept network is the best one seen, not the last.
With ``select_patience`` (early stopping, beyond the paper) a stage ends at a check where its best
validation failure rate has stood for that many episodes without being bettered.
With ``train_noise_pu`` (beyond the paper) each training episode's waveform noise is drawn in a range
(a learner that meets only the design noise arms on a noisier measurement chain's noise).

Episodes run ``parallel_envs`` at a time on the batched plant (trainer/sim.py). Every vector step
adds each live learner's transitions to its replay buffer and calls its ``update()`` once per
transition (a gradient step every ``train_every`` calls; with ``n_step > 1`` the transitions are
n-step returns, trainer/buffers.py). A learner's episode ends at its trip (terminal) or at the
episode horizon (truncation, bootstrapped); with ``tail_cycles`` (beyond the paper) it is truncated
earlier, ``tail_cycles`` after the episode's last event (``FeederSim.learning_window``), where the rest
of the episode is stationary (the learning curves then sum the rewards of that window).
With ``[dqn] teacher_weight > 0`` (beyond the paper) every transition a learner stores is labelled with
the teacher's action in its observation, in every episode (DAgger-style: the teacher labels the
states the learner itself visits), and DQN's large-margin loss pulls the greedy policy toward it.
A learner listed in ``phase_rotation`` (beyond the paper; three-phase relays only, ``check_plant``) trains
on phase-rotated copies of its sampled transitions too (symmetry augmentation, trainer/dqn.py).
Exploration: epsilon decays linearly from ``eps_start`` to ``eps_end`` over ``eps_decay_episodes`` of
the relay's own stage (trainer/dqn.py).

Learning curves: per relay, the episodic reward and whether the episode failed (any relay failing,
trainer/failures.py; as the validation counts) for every training episode. ``episodes_to_converge``:
the first episode at which the 25-episode moving average of the episodic reward has covered 90% of
the way from its first to its final level (mean of the last 10% of episodes).
"""

from __future__ import annotations

import dataclasses
import enum
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch
from tqdm.auto import tqdm

from emulator.blas import one_blas_thread
from emulator.plant.scenarios import EvalClass, Scenarios
from emulator.plant.waveforms import RecordedNoise
from trainer.buffers import NStepAccumulator
from trainer.dqn import DQNAgent, DQNConfig, kernel_threads
from trainer.evaluate import episode_noise
from trainer.failures import classify, episode_failed
from trainer.networks import ObsNormalizer
from trainer.observation import phase_rotations
from trainer.setup import Setup, build_setup, without_rules
from trainer.sim import FeederSim
from trainer.teacher import Arm, pickup_mults, teacher_policies, teacher_settings


class Untrained(enum.Enum):
    """How the relays of later stages act while a stage trains."""

    NULL = "null"        # the paper: the null action 0, never a trip
    TEACHER = "teacher"  # the hand-written teacher (trainer/teacher.py)


@dataclass(frozen=True)
class NestedConfig:
    """The nested schedule (configs [nested])."""

    episodes_per_relay: int = 400        # M of Algorithm 1
    parallel_envs: int = 16              # episodes stepped together on the batched plant
    freeze_trained: bool = True          # freeze relays of earlier stages (prose) or keep training (box)
    train_equal_height_together: bool = False  # train relays of one tree height in one stage
    seeds: int = 1                       # independent seeds for learning curves
    seed: int = 0                        # base seed; seed k of --seeds runs uses seed + k
    normalizer_episodes: int = 64        # episodes of null-action observations to fit the normalizer
    # the learner's episode mix: faults in its primary zone, in its backup zone (the downstream
    # breaker failing in a fraction ``mix_backup_fail`` of those), remote faults (the owning relay's
    # breaker failing in a fraction ``mix_remote_fail``: its own backup clears them), no fault, and
    # (beyond the paper) faults two levels down with that zone's breaker failing, ``mix_outer``: the
    # learner's child clears them as backup while the learner rides through and resets
    mix_local: float = 0.35
    mix_backup: float = 0.30
    mix_backup_fail: float = 0.5
    mix_remote_fail: float = 0.0
    mix_remote: float = 0.20
    mix_none: float = 0.15
    mix_outer: float = 0.0
    # model selection (beyond the paper; 0 / 1 = off): train ``candidates`` independent learners per
    # stage, validate each every ``select_every`` episodes on ``select_episodes`` fixed episodes of the
    # stage's mix, keep the best network seen (lowest episode failure rate, any relay failing)
    candidates: int = 1
    select_every: int = 50
    select_episodes: int = 256
    # the first check once this many episodes are done (0: at select_every), e.g. past the exploration's decay
    select_start: int = 0
    # early stopping (beyond the paper; 0 = off, every episode of episodes_per_relay): a stage ends at a
    # check where its best validation failure rate (over its candidates) was first reached at least
    # this many episodes before and not bettered since
    select_patience: int = 0
    # learning window (beyond the paper; 0 = off, the whole episode): a learner's transitions stop
    # ``tail_cycles`` after the episode's last event (inception, a trip, a breaker opening, the
    # primary deadline of a fault still present); the rest of the episode is stationary and is truncated
    tail_cycles: float = 0.0
    # phase rotation (beyond the paper; empty = off): the relays whose sampled transitions get symmetry
    # augmentation by cyclic phase rotations, three-phase relays only (trainer/dqn.py,
    # trainer.observation.phase_rotations)
    phase_rotation: tuple[str, ...] = ()
    # the relays not trained yet (beyond the paper: "teacher"; the paper: "null", see Untrained)
    untrained: Untrained = Untrained.NULL
    # training noise (beyond the paper; empty = off, the waveform's noise_pu): each training episode's
    # waveform noise drawn uniformly in [lo, hi] (per unit of full scale); validation keeps noise_pu
    train_noise_pu: tuple[float, ...] = ()

    @classmethod
    def from_dict(cls, d: dict) -> NestedConfig:
        known = {f.name for f in fields(cls)}
        bad = set(d) - known
        if bad:
            raise ValueError(f"unknown nested key {sorted(bad)[0]!r}")
        d = dict(d)
        if "untrained" in d and not isinstance(d["untrained"], Untrained):
            try:
                d["untrained"] = Untrained(d["untrained"])
            except ValueError:
                raise ValueError(f"nested.untrained must be one of {', '.join(u.value for u in Untrained)}, "
                                 f"got {d['untrained']!r}") from None
        cfg = cls(**d)
        for name in ("phase_rotation", "train_noise_pu"):
            if isinstance(getattr(cfg, name), list):
                object.__setattr__(cfg, name, tuple(getattr(cfg, name)))
        band = cfg.train_noise_pu
        if not isinstance(band, tuple) or band and (
                len(band) != 2 or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in band)
                or not 0 <= band[0] <= band[1] < 1):
            raise ValueError(f"nested.train_noise_pu must be [] or [lo, hi] with 0 <= lo <= hi < 1, got {band!r}")
        if not isinstance(cfg.phase_rotation, tuple) or not all(isinstance(r, str) for r in cfg.phase_rotation):
            raise ValueError(f"nested.phase_rotation must be a list of relay names, got {cfg.phase_rotation!r}")
        if cfg.select_start < 0:
            raise ValueError(f"nested.select_start must be >= 0, got {cfg.select_start}")
        for name in ("episodes_per_relay", "parallel_envs", "seeds", "normalizer_episodes", "candidates",
                     "select_episodes"):
            if getattr(cfg, name) < 1:
                raise ValueError(f"nested.{name} must be >= 1, got {getattr(cfg, name)}")
        if not cfg.tail_cycles >= 0:
            raise ValueError(f"nested.tail_cycles must be >= 0, got {cfg.tail_cycles}")
        if cfg.select_every < 0:
            raise ValueError(f"nested.select_every must be >= 0, got {cfg.select_every}")
        if cfg.select_patience < 0 or (cfg.select_patience and not cfg.select_every):
            raise ValueError(f"nested.select_patience must be >= 0 (0: off) and needs select_every > 0, "
                             f"got {cfg.select_patience}")
        if cfg.candidates > 1 and not cfg.freeze_trained:
            raise ValueError("nested.candidates > 1 needs freeze_trained = true (the candidates of a stage "
                             "must meet the same earlier relays)")
        if cfg.seed < 0:
            raise ValueError(f"nested.seed must be >= 0, got {cfg.seed}")
        for name in ("freeze_trained", "train_equal_height_together"):
            if not isinstance(getattr(cfg, name), bool):
                raise ValueError(f"nested.{name} must be true or false, got {getattr(cfg, name)!r}")
        mix = (cfg.mix_local, cfg.mix_backup, cfg.mix_remote, cfg.mix_none, cfg.mix_outer)
        fails = (cfg.mix_backup_fail, cfg.mix_remote_fail)
        if any(m < 0 for m in mix) or not all(0 <= f <= 1 for f in fails) or abs(sum(mix) - 1.0) > 1e-9:
            raise ValueError("nested.mix_local + mix_backup + mix_remote + mix_none + mix_outer must be 1 "
                             f"(each >= 0; got {' + '.join(f'{m:g}' for m in mix)}), "
                             "mix_backup_fail and mix_remote_fail in [0, 1]")
        if cfg.mix_local + cfg.mix_remote + cfg.mix_none <= 0:
            raise ValueError("nested.mix_local + mix_remote + mix_none must be > 0 (the episodes every relay "
                             "has; a leaf has no backup or outer ones)")
        return cfg


@dataclass
class RelayCurve:
    reward: list[float]
    failed: list[bool]

    def episodes_to_converge(self) -> int:
        r = np.asarray(self.reward, dtype=float)
        if len(r) < 10:
            return len(r)
        w = min(25, len(r))
        ma = np.convolve(r, np.ones(w) / w, mode="valid")
        first, final = ma[0], r[-max(1, len(r) // 10):].mean()
        target = first + 0.9 * (final - first)
        hit = np.flatnonzero(ma >= target) if final >= first else np.flatnonzero(ma <= target)
        return int(hit[0] + w) if len(hit) else len(r)


@dataclass
class NestedResult:
    agents: dict[str, DQNAgent]
    curves: dict[str, RelayCurve]
    stages: list[list[str]]
    wall_s: float
    seed: int
    validation: dict[str, float]   # per relay: the kept network's validation failure rate (nan: none)
    validation_history: dict[str, list]   # per relay: (candidate, episode, failure rate) of every check

    def without_replay(self) -> NestedResult:
        """This result with its agents' replay buffers dropped (what a finished run keeps and ships)."""
        return dataclasses.replace(self, agents={r: a.without_replay() for r, a in self.agents.items()})


def through_fault_peak_pu(plant: Setup, rng: np.random.Generator, episodes: int, relay_index: int) -> float:
    """The largest phase current (pu) relay ``relay_index`` measures in null-action episodes of
    ``episodes`` local faults in each of its downstream relays' zones (children, grandchildren, ...;
    the evaluation's fault distribution): the through-fault current it must see fall when the
    downstream relay clears. 0 for a relay without children."""
    below = plant.section.descendants(plant.section.names[relay_index])
    if not below:
        return 0.0
    scen = Scenarios.concat([plant.sampler.sample(rng, episodes, cls=EvalClass.LOCAL_FAULT, relay=d)
                             for d in below])
    sim = FeederSim(plant, plant.episode_steps, rng)
    sim.reset(scen)
    peak = 0.0
    for _ in range(plant.episode_steps - 1):
        sim.step()
        peak = max(peak, float(sim.mag[:, relay_index, :3].max()))
    return peak


def fit_normalizer(plant: Setup, rng: np.random.Generator, episodes: int, relay_index: int) -> ObsNormalizer:
    """Normalization of one relay's observation from null-action episodes of the training mix: the
    mean and spread of normal operation (samples before any fault), the magnitudes' spread floored
    at ``norm_std_floor_i_pu`` (currents; with ``through_fault_clip_frac`` raised to keep the relay's
    through-fault current below the clip, ``through_fault_peak_pu`` on ``episodes`` faults per
    downstream zone) and ``norm_std_floor_v_pu`` (voltages), and a clip at ``obs_clip``, on the grid
    of ``input_levels`` (docs/relay_agent.md section 3a, network input)."""
    agent = plant.agent
    through = through_fault_peak_pu(plant, rng, episodes, relay_index) if agent.through_fault_clip_frac > 0 else 0.0
    sim = FeederSim(plant, plant.episode_steps, rng)
    scen = plant.sampler.sample(rng, episodes)
    obs = [sim.reset(scen)[:, relay_index]]
    normal = [np.ones(episodes, dtype=bool)]
    for _ in range(plant.episode_steps - 1):
        obs.append(sim.step().obs[:, relay_index])
        normal.append(~sim.faulted)
    return ObsNormalizer.fit_normal(np.concatenate(obs), np.concatenate(normal), agent.n_magnitudes,
                                    agent.std_floors(through), agent.obs_clip, agent.input_levels)


def training_scenarios(plant: Setup, rng: np.random.Generator, n: int, learners: list[str],
                       cfg: NestedConfig):
    """``n`` training episodes focused on the stage's learners (a learner per episode, uniformly):
    the configured mix of its local, backup-zone, remote, no-fault and outer scenarios. In backup-zone
    episodes the downstream breaker fails with probability ``mix_backup_fail``, so the learner sees
    both cases it must tell apart (hold while the primary clears; trip once it has failed). In remote
    episodes the breaker of the relay owning the faulted zone (if any) fails with probability
    ``mix_remote_fail``: the learner then meets that relay's backup clearing the fault (the evaluation's
    backup class, seen from two levels up), which it must ride through. Remote points lie anywhere
    on the feeder, so few of them are two levels down (2% for R2 and R3 on the IEEE 34 section):
    ``mix_outer`` draws those on purpose, a fault in the zone of a grandchild (child with children
    chosen uniformly, then its child) whose breaker fails, so the learner's child clears it as backup
    with the tightest coordination margin the learner has to respect."""
    focus = rng.integers(0, len(learners), n)
    classes = (EvalClass.LOCAL_FAULT, EvalClass.BACKUP, EvalClass.REMOTE_FAULT, EvalClass.NO_FAULT, None)
    parts = []
    for k, relay in enumerate(learners):
        m = int((focus == k).sum())
        if m == 0:
            continue
        kids = plant.section.relays[relay].children
        parents = [c for c in kids if plant.section.relays[c].children]   # children with children
        w = np.array([cfg.mix_local, cfg.mix_backup if kids else 0.0, cfg.mix_remote, cfg.mix_none,
                      cfg.mix_outer if parents else 0.0])
        counts = rng.multinomial(m, w / w.sum())
        for cls, c in zip(classes, counts, strict=True):
            if c == 0:
                continue
            if cls is None:                          # outer: the child's backup zone, its child failing
                per = rng.multinomial(int(c), np.full(len(parents), 1.0 / len(parents)))
                parts += [plant.sampler.sample(rng, int(q), cls=EvalClass.BACKUP, relay=p)
                          for p, q in zip(parents, per, strict=True) if q]
                continue
            scen = plant.sampler.sample(rng, int(c), cls=cls, relay=relay)
            if cls is EvalClass.BACKUP:
                healthy = rng.random(int(c)) >= cfg.mix_backup_fail
                scen.breaker_fail[healthy] = False
            elif cls is EvalClass.REMOTE_FAULT and cfg.mix_remote_fail > 0:
                stuck = (scen.owner >= 0) & (rng.random(int(c)) < cfg.mix_remote_fail)
                scen.breaker_fail[np.flatnonzero(stuck), scen.owner[stuck]] = True
            parts.append(scen)
    return Scenarios.concat(parts).subset(rng.permutation(n))


def stages_for(plant: Setup, together: bool) -> list[list[str]]:
    return [list(g) for g in plant.section.groups] if together else [[r] for r in plant.section.order]


def validation_scenarios(plant: Setup, rng: np.random.Generator, stage: list[str], cfg: NestedConfig) -> Scenarios:
    """A stage's ``select_episodes`` validation episodes, drawn from the stage's training mix."""
    return training_scenarios(plant, rng, cfg.select_episodes, stage, cfg)


def validation_noise(plant: Setup, noise_seed: int, episodes: int) -> np.ndarray:
    """The waveform noise of validation episodes 0 .. ``episodes`` - 1 of noise seed ``noise_seed`` over a
    training episode, (K, E, C) (the evaluation's per-episode streams, ``episode_noise``): drawn once
    per stage and replayed at each of its checks."""
    return episode_noise(plant, noise_seed, np.arange(episodes)).block(-plant.samples_per_cycle,
                                                                        plant.episode_steps + 1)


def validation_failure(plant: Setup, agents: dict[str, DQNAgent], scen: Scenarios, noise: int | np.ndarray,
                       untrained: dict[int, Callable] | None = None, learners: Sequence[str] = ()) -> np.ndarray:
    """Fraction of the validation episodes ``scen`` that fail (any relay failing, as the evaluation
    counts them), per candidate of the ``learners`` (C,), every trained relay acting greedily, untrained
    ones by ``untrained`` (relay index: policy; the teacher) or else the null action, over the training
    episode length.

    The C candidates run in one simulation of C copies of the episodes, copy c with each learner's
    candidate c; episode e's noise is stream e of the noise seed ``noise`` in every copy (the evaluation's
    per-episode streams; or ``noise`` is their recording, ``validation_noise``), so the candidates
    meet the same episodes and noise and compete on equal terms. The relays that are not learners are
    one-candidate agents acting on every copy.

    Every relay counts, not only the stage's learners: a learner too slow for a fault in its own zone
    is not blamed by the failure rules when an upstream teacher backs it up before the primary
    deadline (the teacher's FP_EARLY_BACKUP). Counting learners only, a learner that never trips
    validated at 0 there and was kept."""
    names = plant.section.names
    E = len(scen)
    C = agents[learners[0]].n_cand if learners else 1
    copies = np.tile(np.arange(E), C)
    if np.ndim(noise) == 0:
        noise = validation_noise(plant, int(noise), E)
    sim = FeederSim(plant, plant.episode_steps, np.random.default_rng(0))   # (its generator unused: the noise is given)
    obs = sim.reset(scen.subset(copies), RecordedNoise(noise[:, copies], -plant.samples_per_cycle))
    acting = [names.index(r) for r in agents]
    for _n in range(plant.episode_steps):
        actions = np.zeros((C * E, len(names)), dtype=np.int64)
        for r in acting:
            by_candidate = C > 1 and names[r] in learners   # candidate c acts on copy c
            x = obs[:, r].reshape(C, E, -1) if by_candidate else obs[:, r]
            actions[:, r] = agents[names[r]].greedy(x).reshape(-1)
        for r, policy in (untrained or {}).items():
            actions[:, r] = policy(obs[:, r])
        obs = sim.step(actions).obs
    return episode_failed(classify(sim.record())).reshape(C, E).mean(axis=1)


def check_plant(plant: Setup, cfg: NestedConfig) -> None:
    """The config's relay names and teacher settings against ``plant`` (a ValueError naming the key)."""
    names = plant.section.names
    for key, values in (("nested.phase_rotation", cfg.phase_rotation),
                        ("teacher.pickup_mult_relay", plant.teacher.pickup_mult_relay),
                        ("teacher.learner_pickup_mult_relay", plant.teacher.learner_pickup_mult_relay)):
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ValueError(f"{key}: unknown relay {unknown[0]!r} (the section's: {', '.join(names)})")
    single = [r for r in cfg.phase_rotation if len(plant.section.relays[r].phases) < 3]
    if single:
        raise ValueError(f"nested.phase_rotation: relay {single[0]!r} is not three-phase (its phases cannot rotate)")
    if cfg.train_noise_pu and plant.waveform.noise_pu <= 0:
        raise ValueError("nested.train_noise_pu needs waveform.noise_pu > 0 (the noise it scales)")
    for learner in (True, False):
        _, s = teacher_settings(plant, **plant.teacher.settings(learner))
        if s["arm"] in (Arm.LEVEL, Arm.LEVEL_UPSTREAM) and not all(pickup_mults(s, names)):
            raise ValueError(f'teacher.arm = "{s["arm"].value}" needs a pickup at every relay '
                             "(pickup_mult, pickup_mult_relay and learner_pickup_mult_relay > 0)")


def train_nested(plant: Setup, dqn: DQNConfig, cfg: NestedConfig, seed: int,
                 progress: bool = True, only: list[str] | None = None) -> NestedResult:
    """Run the nested schedule; ``only`` restricts it to the stages holding these relays (a leaf
    relay can be trained alone: its stage does not depend on the others)."""
    check_plant(plant, cfg)
    plant = without_rules(plant)   # the learners train without the relay rules (docs section 4a)
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    stages = stages_for(plant, cfg.train_equal_height_together)
    if only is not None:
        stages = [s for s in stages if set(s) & set(only)]
    agents: dict[str, DQNAgent] = {}
    curves: dict[str, RelayCurve] = {}
    validation: dict[str, float] = {}
    history: dict[str, list] = {}
    # the teacher (its reset rule by the tick), where the learners' labels or the relays not trained yet need it
    needed = dqn.teacher_weight > 0 or cfg.untrained is Untrained.TEACHER
    teachers = teacher_policies(plant, **plant.teacher.settings()) if needed else {}
    for_untrained = {}   # the teacher acting for a relay not trained yet
    if cfg.untrained is Untrained.TEACHER:
        for_untrained = (teacher_policies(plant, **plant.teacher.settings(learner=False))
                         if plant.teacher.learner_pickup_mult_relay else teachers)

    for stage in stages:
        val_scen, val_noise = None, None
        if cfg.select_every:
            val_scen = validation_scenarios(plant, rng, stage, cfg)
            val_noise = validation_noise(plant, int(rng.integers(2**31)), len(val_scen))
        trained, stage_curves, score, checks = _train_stage(plant, dqn, cfg, rng, stage, agents, val_scen, val_noise,
                                                            progress, "+".join(stage), teachers, for_untrained)
        agents.update(trained)
        curves.update(stage_curves)
        for r in stage:
            history.setdefault(r, []).extend(checks)
            validation[r] = score
    return NestedResult(agents, curves, stages, time.perf_counter() - t0, seed, validation, history)


def blocks(x: np.ndarray, n: int) -> np.ndarray:
    """Rows (E, ...) as (n, E / n, ...): the episodes of each of ``n`` candidates."""
    return x.reshape(n, -1, *x.shape[1:])


def _train_stage(plant: Setup, dqn: DQNConfig, cfg: NestedConfig, rng: np.random.Generator, stage: list[str],
                 trained: dict[str, DQNAgent], val_scen: Scenarios | None, val_noise: np.ndarray | None, progress: bool,
                 label: str, teachers: dict[str, Callable],
                 for_untrained: dict[str, Callable]) -> tuple[dict, dict, float, list]:
    """Train the ``candidates`` candidates of a stage's learners together, with the relays of earlier
    stages in ``trained`` (``teachers``: the teacher per relay, labelling its learner's transitions;
    ``for_untrained``: the teacher acting for a relay not trained yet, empty for untrained = "null").
    Candidate c's episodes are rows ``c * b .. (c + 1) * b - 1`` of every batch
    of ``b`` episodes per candidate. With ``select_every``, the learners' networks are validated every
    ``select_every`` episodes (and at the end) and the best snapshot of each candidate is kept; with
    ``select_patience`` the stage ends early (module docstring). Returns (the best candidate's learner
    agents, its curves, its validation score, [(candidate, episode, score) of every check])."""
    names = plant.section.names
    R = len(names)
    T = plant.episode_steps
    P = cfg.parallel_envs
    C = cfg.candidates
    tail = max(1, round(cfg.tail_cycles * plant.samples_per_cycle)) if cfg.tail_cycles > 0 else 0
    agents = dict(trained)
    learners = [names.index(r) for r in stage]
    curves: dict[str, list[RelayCurve]] = {}
    for r in learners:
        norm = fit_normalizer(plant, rng, cfg.normalizer_episodes, r)
        agents[names[r]] = DQNAgent(dqn, plant.agent.n_obs, plant.agent.n_actions,
                                    seed=[int(rng.integers(2**31)) for _ in range(C)], normalizer=norm,
                                    symmetries=phase_rotations(plant.agent.history)
                                    if names[r] in cfg.phase_rotation else ())
        curves[names[r]] = [RelayCurve([], []) for _ in range(C)]
    frozen = [names.index(r) for r in agents if names.index(r) not in learners and cfg.freeze_trained]
    updating = learners + ([] if cfg.freeze_trained else
                           [names.index(r) for r in agents if names.index(r) not in learners])
    best_score = np.full(C, np.inf)
    best_snap: list[dict | None] = [None] * C
    checks: list[tuple[int, int, float]] = []
    stage_best, stage_best_ep = np.inf, 0   # the best score over the candidates and where it was first reached
    labels = dqn.teacher_weight > 0   # the learners' transitions carry the teacher's action
    untrained = {i: for_untrained[n] for i, n in enumerate(names) if n not in agents and n in for_untrained}

    def store(r: int, parts: list[tuple]) -> None:
        """Candidate c's transitions ``parts[c]`` into its buffer, the teacher labelling all at once."""
        agent = agents[names[r]]
        teacher_actions = [-1] * len(parts)
        if labels and r in learners and any(parts):
            full = [t for t in parts if t]
            lab = teachers[names[r]](np.concatenate([t[0] for t in full]))
            cuts = np.cumsum([len(t[0]) if t else 0 for t in parts])[:-1]
            teacher_actions = np.split(lab, cuts)
        for c, (t, e) in enumerate(zip(parts, teacher_actions, strict=True)):
            if t:
                agent.observe(*t, teacher_action=e, candidate=c)

    def validate() -> None:
        nonlocal stage_best, stage_best_ep
        if val_scen is None:
            return
        # the candidates on the same episodes and noise (they compete on equal terms), in one simulation
        scores = validation_failure(plant, agents, val_scen, val_noise, untrained, [names[r] for r in learners])
        for c, score in enumerate(scores):
            checks.append((c, done_eps, float(score)))
            if score <= best_score[c]:   # on a tie the later, longer-trained network
                best_score[c], best_snap[c] = score, {r: agents[names[r]].snapshot(c) for r in learners}
        if scores.min() < stage_best:
            stage_best, stage_best_ep = float(scores.min()), done_eps

    sim = FeederSim(plant, T, rng)
    bar = tqdm(total=cfg.episodes_per_relay, desc=f"train {label}", unit="ep", disable=not progress, leave=True)
    done_eps = 0
    next_check = max(cfg.select_every, cfg.select_start)
    while done_eps < cfg.episodes_per_relay:
        b = min(P, cfg.episodes_per_relay - done_eps)
        E = C * b
        block = np.arange(E) // b   # each episode's candidate
        episodes = training_scenarios(plant, rng, E, stage, cfg)
        obs = sim.reset(episodes, noise_mult=None if not cfg.train_noise_pu else
                        rng.uniform(*cfg.train_noise_pu, E) / plant.waveform.noise_pu)
        ep_reward = np.zeros((E, R))
        # learners follow the exploration schedule; relays of earlier stages that keep learning
        # (freeze_trained = false) explore at the schedule's end value
        eps = {r: agents[names[r]].epsilon(done_eps if r in learners else 10**9) for r in updating}
        # one n-step accumulator per candidate (relays of earlier stages that keep learning: one, C = 1)
        nstep = {r: [NStepAccumulator(dqn.n_step, dqn.gamma, b) for _ in range(agents[names[r]].n_cand)]
                 for r in updating}
        learn = sim.learning_window(tail)
        done = np.zeros((E, R), dtype=bool)

        for _n in range(T):
            if not (learn[:, None] & ~done[:, learners]).any():
                break
            actions = np.zeros((E, R), dtype=np.int64)
            for r in frozen:
                actions[:, r] = agents[names[r]].greedy(obs[:, r])
            for r in updating:
                agent = agents[names[r]]
                actions[:, r] = agent.act(blocks(obs[:, r], agent.n_cand), eps[r], rng).reshape(-1)
            for r, policy in untrained.items():
                actions[:, r] = policy(obs[:, r])
            res = sim.step(actions)
            done = res.done
            learn_next = sim.learning_window(tail)
            leaving = learn & ~learn_next
            for r in updating:
                n_c = agents[names[r]].n_cand
                live = blocks(res.live[:, r] & learn, n_c)
                o, a, rew = blocks(obs[:, r], n_c), blocks(actions[:, r], n_c), blocks(res.reward[:, r], n_c)
                o_next, d = blocks(res.obs[:, r], n_c), blocks(res.done[:, r], n_c)
                store(r, [acc.push(np.flatnonzero(lv), oc[lv], ac[lv], rc[lv], nc[lv], dc[lv])
                          for acc, lv, oc, ac, rc, nc, dc in zip(nstep[r], live, o, a, rew, o_next, d, strict=True)])
                if leaving.any():   # truncation at the window's end: bootstrap the pending n-step returns
                    store(r, [acc.flush(nc, np.flatnonzero(lv))
                              for acc, nc, lv in zip(nstep[r], o_next, blocks(leaving, n_c), strict=True)])
                agents[names[r]].update(live.sum(axis=1))   # one call per env transition (train_every inside)
            ep_reward += res.reward * learn[:, None]
            obs, learn = res.obs, learn_next
        for r in updating:   # truncation at the horizon: bootstrap the pending n-step transitions
            n_c = agents[names[r]].n_cand
            store(r, [acc.flush(oc) for acc, oc in zip(nstep[r], blocks(obs[:, r], n_c), strict=True)])
        failed = episode_failed(classify(sim.record()))
        for r in learners:
            for c in range(C):
                rows = block == c
                curves[names[r]][c].reward.extend(ep_reward[rows, r].tolist())
                curves[names[r]][c].failed.extend(failed[rows].tolist())
        done_eps += b
        bar.update(b)
        last = curves[names[learners[0]]][0]
        bar.set_postfix(reward=f"{np.mean(last.reward[-50:]):.0f}", fail=f"{np.mean(last.failed[-50:]):.2f}")
        if cfg.select_every and done_eps >= next_check:
            validate()
            next_check += cfg.select_every
            if cfg.select_patience and done_eps - stage_best_ep >= cfg.select_patience:
                break   # early stopping: the stage's best has stood for select_patience episodes
    bar.close()
    pick = 0
    if val_scen is not None:
        if not checks or checks[-1][1] != done_eps:   # the final networks, unless just validated
            validate()
        pick = int(np.argmin(best_score))   # the first candidate on a tie
        for r in learners:
            agents[names[r]].restore(best_snap[pick][r], pick)
    score = float(best_score[pick]) if val_scen is not None else float("nan")
    return ({names[r]: agents[names[r]].candidate(pick) for r in learners},
            {names[r]: curves[names[r]][pick] for r in learners}, score, checks)


def train_seed(config, seed: int) -> NestedResult:
    """The nested training of ``config`` (a validated configuration: ``build_setup``'s and its [dqn] and
    [nested] tables) at ``seed``, built from the config alone, its products on one thread, without
    progress bars; the result without its replay buffers. One task of ``train_seeds``."""
    torch.set_num_threads(1)
    with one_blas_thread(), kernel_threads(1):
        plant = build_setup(config)
        result = train_nested(plant, DQNConfig.from_mapping(config.section("dqn")),
                              NestedConfig.from_dict(config.section("nested")), seed, progress=False)
    return result.without_replay()


def train_seeds(config, seeds: list[int], address: str | None = None) -> list[NestedResult]:
    """``train_seed`` of every seed, each a Ray task (trainer/distributed.py; ``address``: a cluster,
    None: a local one): the serial results, in the order of ``seeds``."""
    from trainer.distributed import run_tasks

    return run_tasks(train_seed, [(config, int(s)) for s in seeds], address)
