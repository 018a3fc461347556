"""Gymnasium and PettingZoo environments of the relay section, over the batched simulator (B = 1).

The trainer itself steps ``trainer.sim.FeederSim`` with many episodes at once; these wrappers give
the same dynamics through the conventional single-episode APIs.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from trainer.setup import Setup
from trainer.sim import FeederSim


def observation_space(plant: Setup, relay: str) -> spaces.Box:
    """Per-unit magnitudes bounded by twice the ADC full scale, breaker 0/1, counter 0..counter_max."""
    c = plant.calibration
    r = plant.section.names.index(relay)
    with np.errstate(divide="ignore", invalid="ignore"):
        top = np.where(c.present[r], 2.0 * c.full_scale[r] / (np.sqrt(2.0) * c.nominal[r]), 1.0)
    m = plant.agent.history
    high = np.concatenate([np.tile(top, m), [1.0, float(plant.agent.counter_max)]]).astype(np.float32)
    return spaces.Box(low=np.zeros_like(high), high=high, dtype=np.float32)


class RelayEnv(gym.Env):
    """One learning relay of the section; the other relays follow given policies or the null action.

    Observation space: ``Box(26,)`` float32: the last 4 steps of the three phase currents and three
    phase voltages (per unit, one-cycle DFT, oldest first; absent phases 0), the breaker status
    (1 closed) and the counter (0 idle; when active the units still to run, counter - phase / tick).
    See docs/relay_agent.md.

    Action space: ``Discrete(11)``: 0 countdown (hold when idle), 1..9 set the counter, 10 reset.

    Reward (the paper's Table III, per step): no fault present: trip -150, hold +3; fault in the
    relay's main zone: trip +120, hold -3; fault in its backup zone after the primary's breaker
    failed: trip +100, hold -2; other faults (outside, or backup before the primary failed): trip -150,
    hold +5.

    Episode end: terminated when the relay issues its trip; truncated after ``episode_cycles``
    cycles of samples. Scenarios come from the plant's sampler (the training mix), seeded only
    through ``reset(seed=)``.
    """

    metadata = {"render_modes": []}

    def __init__(self, plant: Setup, relay: str, policies: dict | None = None, n_steps: int | None = None):
        self.plant = plant
        self.relay = relay
        self.r = plant.section.names.index(relay)
        self.policies = dict(policies or {})
        self.n_steps = n_steps or plant.episode_steps
        self.observation_space = observation_space(plant, relay)
        self.action_space = spaces.Discrete(plant.agent.n_actions)
        self.sim = FeederSim(plant, self.n_steps, np.random.default_rng(0))
        self._obs = None

    def _others(self, obs: np.ndarray) -> np.ndarray:
        acts = np.zeros((1, self.sim.R), dtype=np.int64)
        for name, pol in self.policies.items():
            j = self.plant.section.names.index(name)
            acts[0, j] = int(pol(obs[0, j]))
        return acts

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.sim.rng = self.np_random
        scen = self.plant.sampler.sample(self.np_random, 1)
        self._obs = self.sim.reset(scen)
        info = {"fault_step": int(scen.fault_step[0]), "owner": int(scen.owner[0])}
        return self._obs[0, self.r].copy(), info

    def step(self, action):
        if not self.action_space.contains(int(action)):
            raise ValueError(f"invalid action {action!r} for {self.action_space}")
        acts = self._others(self._obs)
        acts[0, self.r] = int(action)
        res = self.sim.step(acts)
        self._obs = res.obs
        terminated = bool(res.done[0, self.r])
        truncated = not terminated and self.sim.n >= self.n_steps
        return (res.obs[0, self.r].copy(), float(res.reward[0, self.r]), terminated, truncated,
                {"trip": bool(res.trip[0, self.r])})


class RelayParallelEnv(ParallelEnv):
    """All relays of the section as PettingZoo parallel agents (same spaces and rewards as RelayEnv).

    An agent leaves ``agents`` once it has tripped (terminated) or at the horizon (truncated).
    """

    metadata = {"name": "nestrelay_section_v0", "render_modes": []}

    def __init__(self, plant: Setup, n_steps: int | None = None):
        self.plant = plant
        self.possible_agents = list(plant.section.names)
        self.n_steps = n_steps or plant.episode_steps
        self.sim = FeederSim(plant, self.n_steps, np.random.default_rng(0))
        self._rng = np.random.default_rng()
        self.agents = []
        self.observation_spaces = {a: observation_space(plant, a) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(plant.agent.n_actions) for a in self.possible_agents}

    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def action_space(self, agent):
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.sim.rng = self._rng
        obs = self.sim.reset(self.plant.sampler.sample(self._rng, 1))
        self.agents = list(self.possible_agents)
        return ({a: obs[0, i].copy() for i, a in enumerate(self.possible_agents)},
                {a: {} for a in self.possible_agents})

    def step(self, actions: dict):
        acts = np.zeros((1, len(self.possible_agents)), dtype=np.int64)
        for a, act in actions.items():
            acts[0, self.possible_agents.index(a)] = int(act)
        res = self.sim.step(acts)
        idx = {a: i for i, a in enumerate(self.possible_agents)}
        live = list(self.agents)
        obs = {a: res.obs[0, idx[a]].copy() for a in live}
        rew = {a: float(res.reward[0, idx[a]]) for a in live}
        term = {a: bool(res.done[0, idx[a]]) for a in live}
        horizon = self.sim.n >= self.n_steps
        trunc = {a: horizon and not term[a] for a in live}
        infos = {a: {} for a in live}
        self.agents = [a for a in live if not (term[a] or trunc[a])]
        return obs, rew, term, trunc, infos
