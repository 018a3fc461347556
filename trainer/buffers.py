"""Replay buffer (a numpy ring of transitions, sampled uniformly with replacement, optionally with a
share of each minibatch drawn from its decision states) and the
n-step accumulator that turns each environment's one-step transitions into n-step ones."""

from __future__ import annotations

from collections import deque
from typing import NamedTuple

import numpy as np
import torch


class ReplayBatch(NamedTuple):
    """A sampled minibatch: obs (b, n_obs) float32, actions (b,) int64, rewards (b,) float32,
    next_obs (b, n_obs) float32, dones (b,) float32 (1.0 for terminal transitions), steps (b,) float32:
    the transitions' length k (``rewards`` is the discounted sum of k rewards; bootstrap with gamma^k),
    teacher_actions (b,) int64: the teacher's action in ``obs`` (the large-margin loss's label; -1: none)."""

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    dones: torch.Tensor
    steps: torch.Tensor
    teacher_actions: torch.Tensor


class ReplayBuffer:
    """Fixed-capacity ring; ``add`` takes one transition or a batch, the oldest are overwritten.

    ``done`` marks a *terminal* transition (the relay tripped): no bootstrapping from ``next_obs``.
    A truncation at the horizon is not terminal; pass done = False for it.

    A transition whose teacher's label is an action other than 0 (the null action: hold, count down)
    is a *decision state*: the teacher arms or resets there. The buffer keeps their slots in a second
    ring, so ``indices`` can draw a share of a minibatch from them (a slot overwritten since by a
    transition that is not a decision state is replaced by a uniform draw).

    With ``views`` > 1 each observation is stored in that many versions (``obs_views`` and
    ``next_obs_views``, (views, capacity, n_obs); ``add`` takes them as (views, k, n_obs)): a transition
    and its symmetric copies, derived once when stored rather than on every draw (trainer/dqn.py).
    ``obs`` and ``next_obs`` are version 0, the transition itself.
    """

    def __init__(self, capacity: int, n_obs: int, views: int = 1):
        if capacity < 1 or n_obs < 1 or views < 1:
            raise ValueError(f"capacity, n_obs and views must be >= 1, got {capacity}, {n_obs}, {views}")
        self.capacity, self.n_obs, self.views = int(capacity), int(n_obs), int(views)
        self.obs_views = np.zeros((self.views, self.capacity, self.n_obs), dtype=np.float32)
        self.next_obs_views = np.zeros((self.views, self.capacity, self.n_obs), dtype=np.float32)
        self.actions = np.zeros(self.capacity, dtype=np.int64)
        self.rewards = np.zeros(self.capacity, dtype=np.float32)
        self.dones = np.zeros(self.capacity, dtype=np.float32)
        self.steps = np.ones(self.capacity, dtype=np.float32)
        self.teacher_actions = np.full(self.capacity, -1, dtype=np.int64)   # -1: no teacher's label
        self.n_written = 0  # transitions written so far (slot = write index % capacity)
        self.decision_slots = np.zeros(self.capacity, dtype=np.int64)  # ring of decision-state slots
        self.n_decisions = 0  # decision states written so far (the ring holds the last `capacity`)

    obs = property(lambda self: self.obs_views[0], doc="The stored observations (version 0).")
    next_obs = property(lambda self: self.next_obs_views[0], doc="The stored next observations (version 0).")

    @property
    def pos(self) -> int:
        """The next slot to write."""
        return self.n_written % self.capacity

    @property
    def size(self) -> int:
        """Transitions held."""
        return min(self.n_written, self.capacity)

    def __len__(self) -> int:
        return self.size

    @staticmethod
    def _push(ring: np.ndarray, n_pushed: int, values: np.ndarray) -> int:
        """Append ``values`` to ``ring`` (a ring that has taken ``n_pushed`` so far; only its last
        ``len(ring)`` survive); returns the new count."""
        values = values[-len(ring):]
        ring[(n_pushed + np.arange(len(values))) % len(ring)] = values
        return n_pushed + len(values)

    @staticmethod
    def _draw(rng: np.random.Generator, ring: np.ndarray, n_pushed: int, k) -> np.ndarray:
        """``k`` (a count or a shape) entries drawn uniformly with replacement from those ``ring`` holds."""
        return ring[rng.integers(0, min(n_pushed, len(ring)), size=k)]

    def add(self, obs, act, rew, next_obs, done, steps=1, teacher_action=-1) -> None:
        """One transition or a batch of k; with ``views`` > 1, ``obs`` and ``next_obs`` (views, k, n_obs)."""
        obs, next_obs = self._versions(obs, "obs"), self._versions(next_obs, "next_obs")
        k = obs.shape[1]
        act = np.broadcast_to(np.asarray(act, dtype=np.int64).reshape(-1), (k,))
        rew = np.broadcast_to(np.asarray(rew, dtype=np.float32).reshape(-1), (k,))
        done = np.broadcast_to(np.asarray(done, dtype=np.float32).reshape(-1), (k,))
        steps = np.broadcast_to(np.asarray(steps, dtype=np.float32).reshape(-1), (k,))
        teacher_action = np.broadcast_to(np.asarray(teacher_action, dtype=np.int64).reshape(-1), (k,))
        if next_obs.shape[1] != k:
            raise ValueError(f"obs has {k} rows but next_obs has {next_obs.shape[1]}")
        if k > self.capacity:  # only the newest `capacity` survive
            obs, next_obs = obs[:, -self.capacity:], next_obs[:, -self.capacity:]
            act, rew, done, steps, teacher_action = (
                a[-self.capacity:] for a in (act, rew, done, steps, teacher_action))
            k = self.capacity
        idx = (self.pos + np.arange(k)) % self.capacity
        self.obs_views[:, idx] = obs
        self.actions[idx] = act
        self.rewards[idx] = rew
        self.next_obs_views[:, idx] = next_obs
        self.dones[idx] = done
        self.steps[idx] = steps
        self.teacher_actions[idx] = teacher_action
        slots = idx[teacher_action > 0]
        if len(slots):
            self.n_decisions = self._push(self.decision_slots, self.n_decisions, slots)
        self.n_written += k

    def _versions(self, x, name: str) -> np.ndarray:
        """``x`` as (views, k, n_obs) float32: one transition (n_obs,) or k of them (k, n_obs) with one
        view, (views, k, n_obs) with several."""
        x = np.asarray(x, dtype=np.float32)
        if self.views == 1:
            return x.reshape(1, -1, self.n_obs)
        if x.ndim != 3 or x.shape[0] != self.views or x.shape[2] != self.n_obs:
            raise ValueError(f"{name} must be ({self.views}, k, {self.n_obs}) for a buffer of {self.views} views, "
                             f"got {x.shape}")
        return x

    def indices(self, rng: np.random.Generator, batch: int, decision_share: float = 0.0,
                steps: int | None = None) -> np.ndarray:
        """``batch`` slots drawn uniformly with replacement; with ``decision_share`` > 0, the first
        ``round(decision_share * batch)`` of them from the decision states instead (uniformly over
        those the buffer holds; uniform draws where it holds none). With 0 the draws are those of
        ``rng.integers(0, size, batch)`` alone. ``steps``: the batches of that many steps at once,
        (steps, batch): every step's uniform draws first, then every step's decision draws."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        shape = (batch,) if steps is None else (steps, batch)
        idx = rng.integers(0, self.size, size=shape)
        k = round(decision_share * batch)
        if k and self.n_decisions:
            pick = self._draw(rng, self.decision_slots, self.n_decisions, (*shape[:-1], k))
            live = self.teacher_actions[pick] > 0          # not overwritten since by a non-decision transition
            idx[..., :k] = np.where(live, pick, idx[..., :k])
        return idx

    def sample(self, rng: np.random.Generator, batch: int, decision_share: float = 0.0) -> ReplayBatch:
        idx = self.indices(rng, batch, decision_share)
        return ReplayBatch(
            torch.from_numpy(self.obs[idx]),
            torch.from_numpy(self.actions[idx]),
            torch.from_numpy(self.rewards[idx]),
            torch.from_numpy(self.next_obs[idx]),
            torch.from_numpy(self.dones[idx]),
            torch.from_numpy(self.steps[idx]),
            torch.from_numpy(self.teacher_actions[idx]),
        )


class NStepAccumulator:
    """Per-environment n-step returns (Sutton and Barto 7.1) for ``n_envs`` environments.

    ``push`` takes one-step transitions of some environments (``env`` their indices, each environment
    at most once per call, in time order across calls) and returns the n-step transitions completed by
    them as ``(obs, act, ret, next_obs, done, steps)`` arrays: a transition started at step t covers
    ``k = min(n, steps to its episode's end)`` rewards, ``ret = sum_j gamma^j r_{t+j}``, ``next_obs``
    the observation after step ``t + k - 1`` and ``done`` whether that step was terminal. A terminal
    transition completes every pending one of its environment; ``flush`` completes the rest at a
    truncation (bootstrapped from the last observation, k < n). ``n = 1`` passes transitions through.
    """

    def __init__(self, n: int, gamma: float, n_envs: int):
        if n < 1 or n_envs < 1:
            raise ValueError(f"n and n_envs must be >= 1, got {n}, {n_envs}")
        self.n, self.gamma = int(n), float(gamma)
        self.pending: list[deque] = [deque() for _ in range(int(n_envs))]

    def push(self, env, obs, act, rew, next_obs, done) -> tuple:
        if self.n == 1:   # one-step transitions as they are (the paper's DQN, the training hot path)
            k = np.ones(len(np.asarray(env).reshape(-1)), np.float32)
            return (obs, np.asarray(act, np.int64), np.asarray(rew, np.float32), next_obs,
                    np.asarray(done, bool), k) if len(k) else ()
        out = []
        for i, e in enumerate(np.asarray(env).reshape(-1)):
            q = self.pending[e]
            q.append((obs[i], act[i], float(rew[i])))
            if done[i]:
                while q:
                    out.append(self._complete(q, next_obs[i], True))
            elif len(q) == self.n:
                out.append(self._complete(q, next_obs[i], False))
        return self._stack(out)

    def flush(self, last_obs, envs=None) -> tuple:
        """Complete every pending transition of the environments ``envs`` (default all), bootstrapping
        from ``last_obs[e]`` (truncation)."""
        out = []
        for e in range(len(self.pending)) if envs is None else np.asarray(envs).reshape(-1):
            q = self.pending[e]
            while q:
                out.append(self._complete(q, last_obs[e], False))
        return self._stack(out)

    def _complete(self, q: deque, next_obs, done: bool) -> tuple:
        ret = 0.0
        for j, (_, _, r) in enumerate(q):
            ret += self.gamma ** j * r
        o, a, _ = q.popleft()
        return o, a, ret, next_obs, done, len(q) + 1

    @staticmethod
    def _stack(out: list) -> tuple:
        if not out:
            return ()
        o, a, r, no, d, k = zip(*out, strict=True)
        return (np.stack(o), np.asarray(a, np.int64), np.asarray(r, np.float32), np.stack(no),
                np.asarray(d, bool), np.asarray(k, np.float32))
