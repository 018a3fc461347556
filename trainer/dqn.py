"""Double DQN for one relay (CleanRL / SB3 style), the paper's Table IV.

``DQNAgent`` owns an online and a target ``QNetwork``, an Adam optimizer, a ``ReplayBuffer`` and a
numpy generator for minibatch sampling, per *candidate*: ``seed`` a list of seeds makes as many
independent learners, stacked into one network (every weight array carries a leading candidate axis,
every product is one stacked matmul), so the candidates of a stage train in one pass instead of one
after another. The trainer drives it::

    a = agent.act(obs, agent.epsilon(episode), rng)      # batched epsilon-greedy
    ... step the environments ...
    agent.observe(obs, a, r, next_obs, terminated)       # terminated = the relay tripped
    loss = agent.update()                                # None until learning starts

With several candidates ``act`` takes (C, B, n_obs), ``observe`` names its ``candidate`` and
``update(calls)`` takes each candidate's count of calls (one per transition it stored). A candidate's
steps, draws and bits are those it would take alone with its seed on the same transitions: the
stacked products are per candidate the products of one network, and a candidate with fewer steps
due than another sits the extra steps out (no draw, no range, no Adam step).

Update (one gradient step, repeated ``gradient_steps`` times every ``train_every`` calls):

- target ``y = r + gamma^k * (1 - done) * Q_target(s', argmax_a Q_online(s', a))`` (double DQN; with
  ``double_dqn = False``: ``max_a Q_target(s', a)``), computed without gradient; ``k`` is the
  transition's length (1, or up to ``n_step`` with n-step returns, where ``r`` is the discounted sum
  of k rewards: ``trainer.buffers.NStepAccumulator``);
- with ``action_gap_alpha = alpha > 0`` (beyond the paper: advantage learning, Bellemare et al. 2016,
  "Increasing the action gap"): ``y -= alpha * (max_b Q_target(s, b) - Q_target(s, a))``. The greedy
  policy is preserved and every suboptimal action's gap to it grows to about ``1 / (1 - alpha)`` times
  its true value, so fewer small errors in the Q-values (int8 quantization) flip the argmax;
- loss ``mean((Q_online(s, a) - y)^2)`` (MSE); one Adam step;
- with ``teacher_weight = lam > 0`` (beyond the paper: the large-margin loss of DQfD, Hester et al.
  2018, "Deep Q-learning from demonstrations"), transitions stored with the teacher's action ``a_E``
  (``observe(..., teacher_action=)``; -1: none) add ``lam / b * sum (max_a [Q_online(s, a) + l (a != a_E)]
  - Q_online(s, a_E))`` over the batch's labelled rows, ``l = teacher_margin``: the teacher's action
  must lead every other by ``l`` in Q, while the TD term keeps the values consistent with the reward;
- with ``decision_share = s > 0`` (beyond the paper), a share ``s`` of each minibatch is drawn from
  the buffer's decision states, the transitions whose teacher's label arms or resets
  (``ReplayBuffer.indices``); the rest, and every minibatch with ``s = 0``, uniformly;
- soft target update after every gradient step: ``theta_target <- theta_target + tau (theta - theta_target)``;

The step is one compiled kernel (trainer/kernel/ndq.c, cffi in API mode: ``trainer.build_kernel``; no
other implementation, and no step without it), on the networks' own parameter memory (the parameters
of every candidate's ``q`` and ``q_target`` are views of one (C, n) array each): the MLP forward and
backward, Adam (torch's algorithm and defaults: betas 0.9/0.999, eps 1e-8, no weight decay, per
candidate its own step count) and the soft update, for all the steps an ``update`` call is due in one
call. The online network's forward pass on ``s`` and on ``s'`` is one pass over the 2b rows (the ranges
observed on the first b), the target network's likewise. Every 64 steps Adam moments below 1e-30 in
magnitude are flushed to 0, which keeps the arrays free of slow subnormals and changes no update by
more than 1e-22. Rounding is half to even (numpy's ``rint``), the float32 operations numpy's, with
multiply-adds fused on a CPU with FMA (as a BLAS does); a run's bits repeat on one machine. The tests
keep the same step with autograd and ``torch.optim.Adam`` as the reference the kernel must agree with.
The acting forward pass (``q_values``) runs in the kernel too.

Observations are normalized by the agent's ``ObsNormalizer`` before they reach the network and before
they are stored (the buffer holds normalized observations); the candidates share it.

Symmetry augmentation (beyond the paper, ``symmetries``: feature permutations such as
``trainer.observation.phase_rotations``): every sampled transition is replaced, with equal probability, by
itself or one of its permuted copies, the same permutation for ``s`` and ``s'`` (raw values permuted,
then normalized and clipped again; the replay buffer keeps every copy, derived once when the transition
is stored, ``views``). A relay should answer a fault on phase a as it answers the same
fault on phase b; without it a policy can be blind to one phase's faults. On an unbalanced feeder,
though, the phases a fault involves also tell where it is (laterals carry different phases), and the
rotation erases that cue.

Quantization-aware training (beyond the paper, ``qat``; trainer/networks.py and docs/relay_agent.md
section 3b): both networks are ``QNetwork(qat=True)``, every forward pass (acting, targets, the
gradient pass) is the fake-quantized network the int8 export will reproduce, and the gradient is the
straight-through estimator's. The activation ranges (``act_max``) are observed only in the online
network's gradient pass on the batch's observations, which runs first in a step (so the double-DQN
argmax and the gradient use the same, updated ranges). QAT starts with the first gradient step (at
``learning_starts``): the ranges need training forward passes, so until then each hidden layer runs as a
plain ReLU (weights already rounded); the first batch's maxima initialise the moving averages, and the
network is never trained in float, so there is no float solution for the rounding to spoil later.
The target network gets the online network's ranges copied after every gradient step (not
Polyak-averaged): they are statistics of the activations, already smoothed by the 0.01 moving
average, and a copy gives the target network valid ranges from the first step on (a soft update
would start it from 0, unquantized, for ~1 / tau steps). The rounding (weight codes and scales, bias
codes, activation scales) is derived once per network and gradient step: the acting network's is
kept while the parameters and ranges hold the values it was derived from (compared by value).

Exploration schedule (``epsilon(episode)``, episode counted from 0): linear in episodes from
``eps_start`` at episode 0 to ``eps_end`` at episode ``eps_decay_episodes``, constant ``eps_end`` after
(``eps_decay_episodes = 0``: ``eps_end`` throughout).

The gradient steps of a call run the candidates on up to ``kernel_threads()`` threads of the kernel
(each thread whole candidates: the results do not depend on the count); ``with kernel_threads(n):``
sets it for a block (a Ray task: one thread, as its process has one core).
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch

from trainer.buffers import ReplayBatch, ReplayBuffer
from trainer.networks import (
    ObsNormalizer,
    QNetwork,
)


@dataclass(frozen=True)
class DQNConfig:
    """Double DQN hyperparameters (``[dqn]``; Table IV of the paper: ``configs/paper.toml``)."""

    hidden: tuple[int, ...] = (128, 64)
    """Hidden layer widths of the MLP (ReLU after each)."""
    buffer_size: int = 10000
    """Replay buffer capacity in transitions (oldest overwritten)."""
    batch_size: int = 32
    """Minibatch size of each gradient step (uniform sampling with replacement)."""
    tau: float = 0.005
    """Soft target update rate, applied after every gradient step (1.0 = hard copy)."""
    learning_rate: float = 0.0005
    """Adam learning rate (constant, the paper)."""
    gamma: float = 0.95
    """Discount factor."""
    double_dqn: bool = True
    """Double DQN target (online argmax, target value); False for the plain DQN max target."""
    eps_start: float = 1.0
    """Exploration epsilon at episode 0."""
    eps_end: float = 0.02
    """Exploration epsilon from episode ``eps_decay_episodes`` on."""
    eps_decay_episodes: int = 150
    """Episodes of the linear decay from ``eps_start`` to ``eps_end``."""
    learning_starts: int = 1000
    """Transitions stored before the first gradient step (never fewer than ``batch_size``)."""
    train_every: int = 1
    """``update()`` trains on every ``train_every``-th call (the trainer calls it once per env step)."""
    gradient_steps: int = 2
    """Gradient steps per training call (the paper does not state its update rate; two per
    transition gives the bootstrapped fault-state values time to settle within a few hundred
    episodes)."""
    n_step: int = 1
    """Length of the returns stored in the buffer (1: the paper's one-step DQN). Longer returns
    carry a trip's reward back through the counter's countdown in fewer updates."""
    action_gap_alpha: float = 0.0
    """Advantage learning's alpha in [0, 1) (0: the paper's double DQN target; see the module
    docstring)."""
    teacher_weight: float = 0.0
    """Weight lambda of the large-margin loss on teacher-labelled transitions (0: off, the paper's
    loss; see the module docstring)."""
    teacher_margin: float = 0.0
    """The margin l (Q units) by which the teacher's action must lead every other action."""
    decision_share: float = 0.0
    """Share of each minibatch drawn from the buffer's decision states, the transitions whose teacher's
    label arms or resets (beyond the paper; 0: uniform sampling; ``ReplayBuffer.indices``). The
    states that decide coordination are a few percent of a stage's transitions."""
    qat: bool = False
    """Quantization-aware training (False: the paper's float training; see the module docstring)."""

    def __post_init__(self):
        if isinstance(self.hidden, list):
            object.__setattr__(self, "hidden", tuple(self.hidden))
        h = self.hidden
        if (not isinstance(h, tuple) or not h
                or any(isinstance(x, bool) or not isinstance(x, int) or x < 1 for x in h)):
            raise ValueError(f"[dqn] hidden must be a non-empty list of positive integers, got {h!r}")
        for key, lo in (("buffer_size", 1), ("batch_size", 1), ("eps_decay_episodes", 0), ("learning_starts", 0),
                        ("train_every", 1), ("gradient_steps", 1), ("n_step", 1)):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"[dqn] {key} must be an integer >= {lo}, got {v!r}")

        def num(key):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"[dqn] {key} must be a finite number, got {v!r}")
            return v

        if not 0 < num("tau") <= 1:
            raise ValueError(f"[dqn] tau must be in (0, 1], got {self.tau!r}")
        if not num("learning_rate") > 0:
            raise ValueError(f"[dqn] learning_rate must be > 0, got {self.learning_rate!r}")
        if not 0 <= num("gamma") <= 1:
            raise ValueError(f"[dqn] gamma must be in [0, 1], got {self.gamma!r}")
        for key in ("eps_start", "eps_end"):
            if not 0 <= num(key) <= 1:
                raise ValueError(f"[dqn] {key} must be in [0, 1], got {getattr(self, key)!r}")
        for key in ("teacher_weight", "teacher_margin"):
            if not num(key) >= 0:
                raise ValueError(f"[dqn] {key} must be >= 0, got {getattr(self, key)!r}")
        if not 0 <= num("decision_share") <= 1:
            raise ValueError(f"[dqn] decision_share must be in [0, 1], got {self.decision_share!r}")
        if not 0 <= num("action_gap_alpha") < 1:
            raise ValueError(f"[dqn] action_gap_alpha must be in [0, 1), got {self.action_gap_alpha!r}")
        for key in ("double_dqn", "qat"):
            if not isinstance(getattr(self, key), bool):
                raise ValueError(f"[dqn] {key} must be true or false, got {getattr(self, key)!r}")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"[dqn] batch_size {self.batch_size} exceeds buffer_size {self.buffer_size}")

    @classmethod
    def from_mapping(cls, data: Mapping) -> DQNConfig:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"[dqn] unknown key {unknown[0]!r} (expected one of {', '.join(sorted(names))})")
        return cls(**dict(data))


class DQNAgent:
    """Double DQN learners and epsilon-greedy actors for one relay, ``len(seed)`` candidates stacked
    (an int ``seed``: one).

    A candidate's seed fixes its network initialization (without touching torch's global generator)
    and its minibatch sampling generator. ``normalizer`` defaults to the identity. With one candidate
    the arrays in and out have no candidate axis (``q``, ``q_target``, ``buffer``, ``rng``,
    ``n_updates``, ``n_transitions`` are that candidate's); ``candidate(c)`` splits one off.
    """

    def __init__(self, cfg: DQNConfig, n_obs: int = 26, n_act: int = 11, seed: int | Sequence[int] = 0,
                 normalizer: ObsNormalizer | None = None, symmetries=()):
        seeds = [int(seed)] if isinstance(seed, int | np.integer) else [int(s) for s in seed]
        if not seeds:
            raise ValueError("DQNAgent needs at least one seed (one per candidate)")
        self.symmetries = [np.asarray(p, dtype=np.int64) for p in symmetries]
        if any(sorted(p.tolist()) != list(range(n_obs)) for p in self.symmetries):
            raise ValueError(f"symmetries must be permutations of the {n_obs} features")
        self.cfg = cfg
        self.n_obs, self.n_act = int(n_obs), int(n_act)
        self.n_cand = C = len(seeds)
        self.normalizer = normalizer if normalizer is not None else ObsNormalizer.identity(self.n_obs)
        if self.normalizer.n_obs != self.n_obs:
            raise ValueError(f"normalizer has {self.normalizer.n_obs} features, expected {self.n_obs}")
        self.qs, self.q_targets = [], []
        for s in seeds:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(s)
                q = QNetwork(self.n_obs, self.n_act, cfg.hidden, qat=cfg.qat)
                q_target = QNetwork(self.n_obs, self.n_act, cfg.hidden, qat=cfg.qat)
            if cfg.qat:   # the first layer's bias rounds at the input grid's scale (0: no grid, float bias)
                q.in_scale.fill_(float(self.normalizer.step))
            q_target.load_state_dict(q.state_dict())
            q_target.requires_grad_(False)
            self.qs.append(q)
            self.q_targets.append(q_target)
        n_par = sum(p.numel() for p in self.qs[0].parameters())
        n_hidden = len(cfg.hidden)
        self._flat = np.stack([_params_of(q) for q in self.qs])
        self._flat_t = np.stack([_params_of(q) for q in self.q_targets])
        self._amax = np.zeros((C, n_hidden), np.float32)     # activation ranges (QAT), online ...
        self._amax_t = np.zeros((C, n_hidden), np.float32)   # ... and target
        self._grad = np.zeros((C, n_par), np.float32)   # the last step's gradient
        self._link()
        self.buffers = [ReplayBuffer(cfg.buffer_size, self.n_obs, 1 + len(self.symmetries)) for _ in seeds]
        self.rngs = [np.random.default_rng(s) for s in seeds]
        self.transitions = np.zeros(C, np.int64)   # stored so far, per candidate
        self.updates = np.zeros(C, np.int64)       # gradient steps taken, per candidate
        self._calls = np.zeros(C, np.int64)
        self.last_target: np.ndarray | None = None   # (C, b) the targets of each candidate's last step
        self.lr = float(cfg.learning_rate)   # the Adam rate
        self._m = np.zeros((C, n_par), np.float32)
        self._v = np.zeros((C, n_par), np.float32)

    # ---------------------------------------------------------------- memory layout
    def _link(self) -> None:
        """Point every candidate's networks at its rows of the stacked arrays (parameters and ranges)."""
        for arrays, nets, amax in ((self._flat, self.qs, self._amax), (self._flat_t, self.q_targets, self._amax_t)):
            for c, net in enumerate(nets):
                off = 0
                for prm in net.parameters():
                    n = prm.numel()
                    prm.data = torch.from_numpy(arrays[c, off:off + n].reshape(tuple(prm.shape)))
                    off += n
                if self.cfg.qat:
                    net.act_max = torch.from_numpy(amax[c])
        self._in_scale = np.float32(self.qs[0].in_scale.item()) if self.cfg.qat else np.float32(0.0)
        self._kernel = _Kernel(self)

    def __setstate__(self, state):
        # copy.deepcopy / pickle copy the torch parameters and the stacked arrays separately: point the
        # copy's networks at its own arrays (the arrays hold the values, and the Adam state stays).
        self.__dict__.update(state)
        for key, val in state.items():   # Ray hands out read-only arrays (zero-copy): the agent writes its own
            if isinstance(val, np.ndarray) and not val.flags.writeable:
                setattr(self, key, val.copy())
        self._link()

    def candidate(self, c: int) -> DQNAgent:
        """Candidate ``c`` alone, as a one-candidate agent: its own copy of the networks and arrays; its
        replay buffer and generator are the stacked agent's objects (the stacked agent is done with)."""
        one = slice(c, c + 1)
        state = dict(self.__dict__)
        for key, val in self.__dict__.items():
            if isinstance(val, np.ndarray) and val.ndim and val.shape[0] == self.n_cand and key != "_in_scale":
                state[key] = val[one].copy()
        for key in ("qs", "q_targets"):
            state[key] = [copy.deepcopy(self.__dict__[key][c])]
        for key in ("buffers", "rngs"):
            state[key] = [self.__dict__[key][c]]
        state["n_cand"] = 1
        out = DQNAgent.__new__(DQNAgent)
        out.__setstate__(state)
        return out

    def without_replay(self) -> DQNAgent:
        """A copy without replay buffers (``buffer`` None): the networks, normalizer, Adam state and
        counts, what a finished run keeps."""
        state = dict(self.__dict__)
        state["buffers"] = [None] * self.n_cand
        out = DQNAgent.__new__(DQNAgent)
        out.__setstate__(copy.deepcopy(state))
        return out

    def _single(self, name: str):
        if self.n_cand != 1:
            raise ValueError(f"DQNAgent.{name} is a one-candidate attribute (this agent has {self.n_cand}): "
                             "use candidate(c)")
        return getattr(self, name + "s" if name in ("buffer", "rng", "q", "q_target") else name)[0]

    q = property(lambda self: self._single("q"), doc="The online network (one candidate).")
    q_target = property(lambda self: self._single("q_target"), doc="The target network (one candidate).")
    buffer = property(lambda self: self._single("buffer"), doc="The replay buffer (one candidate).")
    rng = property(lambda self: self._single("rng"), doc="The sampling generator (one candidate).")
    n_updates = property(lambda self: int(self._single("updates")), doc="Gradient steps taken (one candidate).")
    n_transitions = property(lambda self: int(self._single("transitions")), doc="Transitions stored (one candidate).")

    def _acting(self) -> np.ndarray:
        """The online network as the acting forward pass uses it (``ndq_round``: with QAT the
        fake-quantized weights, the biases at their int32 rounding, the hidden outputs' scales; (C, R)
        float32), derived again only when its parameters or ranges changed (compared by value: the torch
        modules' views, ``restore`` and the steps all write in place)."""
        k = self._kernel
        if k.key is None or not (np.array_equal(k.key[0], self._flat) and np.array_equal(k.key[1], self._amax)):
            k.call("ndq_round", self.n_cand, self._flat, self._amax, k.rounded)
            k.key = (self._flat.copy(), self._amax.copy())
        return k.rounded

    # ---------------------------------------------------------------- acting
    def epsilon(self, episode: int) -> float:
        """Linear decay: ``eps_start`` at episode 0 to ``eps_end`` at ``eps_decay_episodes``, then flat."""
        c = self.cfg
        if c.eps_decay_episodes == 0:
            return float(c.eps_end)
        frac = min(max(episode, 0) / c.eps_decay_episodes, 1.0)
        return float(c.eps_start + (c.eps_end - c.eps_start) * frac)

    def _stacked(self, obs) -> np.ndarray:
        """Raw observations as (C, B, n_obs): (B, n_obs) or (n_obs,) for one candidate."""
        x = np.asarray(obs)
        if self.n_cand == 1 and x.ndim < 3:
            return x.reshape(1, -1, self.n_obs)
        if x.ndim != 3 or x.shape[0] != self.n_cand:
            raise ValueError(f"observations for {self.n_cand} candidates must be (C, B, {self.n_obs}), got {x.shape}")
        return x

    def q_values(self, obs) -> np.ndarray:
        """Q values float32 of raw observations: (B, n_act) of (B, n_obs) for one candidate, else
        (C, B, n_act) of (C, B, n_obs)."""
        q = self._q(self.normalizer.apply(self._stacked(obs)))
        return q[0] if self.n_cand == 1 and np.ndim(obs) < 3 else q

    def _q(self, x: np.ndarray) -> np.ndarray:
        """Q values (C, B, n_act) float32 of normalized observations (C, B, n_obs)."""
        x = np.ascontiguousarray(x, np.float32)
        rows = x.shape[1]
        q = np.empty((self.n_cand, rows, self.n_act), np.float32)
        k = self._kernel
        k.call("ndq_forward", self.n_cand, self._acting(), x, rows, q, k.work(rows))
        return q

    def snapshot(self, c: int = 0) -> dict:
        """A copy of candidate ``c``'s online network parameters (``restore`` puts them back)."""
        return {k: v.detach().clone() for k, v in self.qs[c].state_dict().items()}

    def restore(self, snap: dict, c: int = 0) -> None:
        """Load a ``snapshot`` into candidate ``c``'s online network in place (its views stay)."""
        with torch.no_grad():
            for k, p in self.qs[c].state_dict().items():
                p.copy_(snap[k])

    def greedy(self, obs) -> np.ndarray:
        """Greedy actions int64 (lowest index on ties): (B,) for one candidate, else (C, B)."""
        return self.q_values(obs).argmax(axis=-1)

    def act(self, obs, epsilon: float, rng: np.random.Generator) -> np.ndarray:
        """Epsilon-greedy actions, shaped as ``greedy``; draws one uniform and one random action per
        action from ``rng``."""
        a = self.greedy(obs)
        explore = rng.random(a.shape) < epsilon
        rand = rng.integers(0, self.n_act, size=a.shape)
        return np.where(explore, rand, a)

    # ---------------------------------------------------------------- learning
    def observe(self, obs, act, rew, next_obs, done, steps=1, teacher_action=-1, candidate: int = 0) -> None:
        """Store a transition or a batch of them in ``candidate``'s buffer (``done``: terminal, no
        bootstrap; ``steps``: the transitions' length k, bootstrapped with gamma^k; ``teacher_action``: the
        teacher's action in ``obs``, the large-margin loss's label, -1 for none)."""
        c = candidate
        o = self.normalizer.apply(obs).reshape(-1, self.n_obs)
        self.buffers[c].add(self.views(o), act, rew, self.views(self.normalizer.apply(next_obs)), done, steps,
                            teacher_action)
        self.transitions[c] += o.shape[0]

    def views(self, x: np.ndarray) -> np.ndarray:
        """Normalized observations (k, n_obs) and their permuted copies, (1 + len(symmetries), k, n_obs):
        copy j > 0 is the raw values under the j-th permutation, normalized again (the module
        docstring); the replay buffer stores them all, so a draw picks a copy instead of deriving it."""
        x = np.asarray(x, np.float32).reshape(-1, self.n_obs)
        if not self.symmetries:
            return x[None]
        raw = self.normalizer.invert(x)
        return np.stack([x] + [self.normalizer.apply(raw[:, perm]) for perm in self.symmetries])

    def _symmetry_pick(self, rng: np.random.Generator, rows: int) -> np.ndarray:
        """Each row's symmetry, 0 (none) or k (the k-th permutation), uniformly: one draw per row from
        ``rng``, none without symmetries."""
        if not self.symmetries:
            return np.zeros(rows, np.int64)
        return rng.integers(0, len(self.symmetries) + 1, size=rows)

    def train_step(self, batch: ReplayBatch) -> float:
        """One gradient step of a one-candidate agent on ``batch`` and a soft target update; returns the
        loss. The targets are kept in ``last_target`` ((1, b) float32)."""
        self._single("updates")
        x = np.concatenate([batch.obs.numpy(), batch.next_obs.numpy()])[None, None]
        cols = {name: getattr(batch, name).numpy()[None, None] for name in _COLUMNS}
        return float(self._train(x, cols, np.ones(1, np.int64))[0])

    def update(self, calls=1):
        """Train if due (see ``DQNConfig``): ``calls`` counts one call per stored transition (per
        candidate: an int or a (C,) array). Returns the last loss (one candidate: a float, or None when
        no step was taken; several: a (C,) array, NaN for a candidate that took none).

        The minibatches of all the steps due are drawn first, per candidate from its generator: every
        step's slots (``ReplayBuffer.indices`` with ``steps``), then every step's rows' symmetries;
        one gather of the drawn copies serves all of them and the kernel takes the steps."""
        c = self.cfg
        calls = np.broadcast_to(np.asarray(calls, np.int64), (self.n_cand,))
        due = (self._calls + calls) // c.train_every - self._calls // c.train_every   # calls due to train
        self._calls = self._calls + calls
        ready = self.transitions >= max(c.learning_starts, c.batch_size)
        n_steps = np.where(ready, due * c.gradient_steps, 0).astype(np.int64)
        losses = np.full(self.n_cand, np.nan)
        if n_steps.any():
            x, cols = self._sample(n_steps)
            losses = np.where(n_steps > 0, self._train(x, cols, n_steps), np.nan)
        if self.n_cand == 1:
            return None if np.isnan(losses[0]) else float(losses[0])
        return losses

    def _sample(self, n_steps: np.ndarray) -> tuple[np.ndarray, dict]:
        """The minibatches of candidate c's ``n_steps[c]`` steps (``update``'s draws): x (K, C, 2b, n_obs)
        = [obs; next_obs] normalized and augmented, and the columns ``_COLUMNS`` (K, C, b)."""
        b, C, K = self.cfg.batch_size, self.n_cand, int(n_steps.max())
        x = np.empty((K, C, 2 * b, self.n_obs), np.float32)   # the kernel reads a candidate's first n_steps
        cols = {name: np.full((K, C, b), fill, dtype) for name, (dtype, fill) in _COLUMNS.items()}
        for cand in np.flatnonzero(n_steps):
            n, buf, rng = int(n_steps[cand]), self.buffers[cand], self.rngs[cand]
            idx = buf.indices(rng, b, self.cfg.decision_share, steps=n)
            row = self._symmetry_pick(rng, n * b).reshape(n, b) * buf.capacity + idx   # the copy drawn, its slot
            for views, out in ((buf.obs_views, x[:n, cand, :b]), (buf.next_obs_views, x[:n, cand, b:])):
                np.take(views.reshape(-1, self.n_obs), row, axis=0, out=out, mode="clip")   # in range: no bounds pass
            for name in cols:
                np.take(getattr(buf, name), idx, axis=0, out=cols[name][:n, cand], mode="clip")
        return x, cols

    def _train(self, x: np.ndarray, cols: dict, n_steps: np.ndarray) -> np.ndarray:
        """Candidate c's first ``n_steps[c]`` gradient steps on x (K, C, 2b, n_obs) and ``cols`` (K, C, b)
        by the kernel (``ndq_train``); returns each candidate's last loss (C,) float64 (NaN: no step)
        and keeps its last targets in ``last_target``."""
        k = self._kernel
        b = x.shape[2] // 2
        loss = np.full(self.n_cand, np.nan)
        if self.last_target is None or self.last_target.shape != (self.n_cand, b):
            self.last_target = np.full((self.n_cand, b), np.nan, np.float32)
        c = {name: np.ascontiguousarray(cols[name], dtype) for name, (dtype, _) in _COLUMNS.items()}
        k.hyper.learning_rate = self.lr
        threads = min(_THREADS[0], self.n_cand, k.lib.NDQ_MAX_THREADS)
        k.call("ndq_train", k.hyper, self.n_cand, x.shape[0], b, np.ascontiguousarray(n_steps, np.int64),
               self._flat, self._flat_t, self._m, self._v, self._grad, self._amax, self._amax_t, self.updates,
               np.ascontiguousarray(x, np.float32), c["actions"], c["rewards"], c["dones"], c["steps"],
               c["teacher_actions"], loss, self.last_target, k.work(2 * b, threads), threads)
        return loss


_COLUMNS = {"actions": (np.int64, 0), "rewards": (np.float32, 0.0), "dones": (np.float32, 0.0),
            "steps": (np.float32, 1.0), "teacher_actions": (np.int64, -1)}
"""The minibatch's columns besides the observations (as ``ReplayBuffer`` stores them) and their fill
for the steps a candidate does not take."""

_CTYPES = {np.dtype(np.float32): "float[]", np.dtype(np.float64): "double[]", np.dtype(np.int64): "int64_t[]"}
"""The C element type of each array dtype the kernel takes (every array C-contiguous)."""

_NDQ: list = []   # the compiled kernel module, once loaded
_THREADS = [os.cpu_count() or 1]   # ndq_train's threads (at most the candidates and NDQ_MAX_THREADS)


@contextlib.contextmanager
def kernel_threads(n: int):
    """The gradient steps on ``n`` threads in the block (the default: the machine's CPUs), then as
    before. The count changes no result, only the time."""
    prev, _THREADS[0] = _THREADS[0], max(1, int(n))
    try:
        yield
    finally:
        _THREADS[0] = prev


def _ndq():
    """The compiled kernel (``trainer._ndq``: trainer/kernel/ndq.c), built in place on first use when
    missing or stale (trainer/build_kernel.py). There is no other implementation of the step: a
    kernel that cannot be built or loaded is one error line."""
    if not _NDQ:
        try:
            from trainer.build_kernel import NDQ

            _NDQ.append(NDQ.load())
        except Exception as exc:  # noqa: BLE001 - any failure to build or load: no DQN step
            why = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise RuntimeError(f"the DQN kernel trainer/kernel/ndq.c cannot be built or loaded (a C compiler "
                               f"and cffi are needed): {type(exc).__name__}: {why}") from None
    return _NDQ[0]


_STATUS = {1: "bad network shape or step counts", 2: "an action or teacher's action outside 0..n_act-1"}


class _Kernel:
    """An agent's handle on the compiled kernel: its network and hyperparameter structs and scratch
    arrays. Not copied: a copy or an unpickled agent gets its own (``__reduce__``)."""

    def __init__(self, agent: DQNAgent | None = None):
        self.key = None   # the (parameters, ranges) the acting network was rounded from
        if agent is None:
            return
        mod = _ndq()
        self.ffi, self.lib = mod.ffi, mod.lib
        cfg = agent.cfg
        widths = (agent.n_obs, *cfg.hidden, agent.n_act)
        if len(widths) - 1 > self.lib.NDQ_MAX_LAYERS:
            raise ValueError(f"[dqn] hidden: at most {self.lib.NDQ_MAX_LAYERS - 1} hidden layers, "
                             f"got {len(cfg.hidden)}")
        self.net = self.ffi.new("ndq_net *", {"n_layers": len(widths) - 1, "width": list(widths),
                                             "qat": int(cfg.qat), "in_scale": float(agent._in_scale)})
        self.hyper = self.ffi.new("ndq_hyper *", {
            "double_dqn": int(cfg.double_dqn), "gamma": cfg.gamma,
            "action_gap_alpha": cfg.action_gap_alpha, "teacher_weight": cfg.teacher_weight,
            "teacher_margin": cfg.teacher_margin, "tau": cfg.tau, "learning_rate": cfg.learning_rate})
        self.rounded = np.zeros((agent.n_cand, self.lib.ndq_rounded_size(self.net)), np.float32)
        self._work = np.zeros(0, np.float32)

    def __reduce__(self):
        return (_Kernel, ())

    def work(self, rows: int, threads: int = 1) -> np.ndarray:
        """Scratch for a call on ``rows`` rows on ``threads`` threads (grown as needed)."""
        n = self.lib.ndq_work_size(self.net, rows) * threads
        if self._work.size < n:
            self._work = np.zeros(n, np.float32)
        return self._work

    def call(self, name: str, *args) -> None:
        """``lib.<name>(net, *args)``, numpy arrays passed as pointers to their (C-contiguous) data."""
        ptrs = [self.ffi.from_buffer(_CTYPES[a.dtype], a, require_writable=False) if isinstance(a, np.ndarray)
                else a for a in args]
        status = getattr(self.lib, name)(self.net, *ptrs)
        if status != self.lib.NDQ_OK:
            raise ValueError(f"DQN kernel {name}: {_STATUS.get(status, f'status {status}')}")


def _params_of(net: QNetwork) -> np.ndarray:
    """``net``'s parameters as one flat float32 array (``net.parameters()`` order)."""
    return np.concatenate([p.detach().numpy().ravel() for p in net.parameters()]).astype(np.float32)
