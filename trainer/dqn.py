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

The step is written out in float32 numpy on the networks' own parameter memory (the parameters of
every candidate's ``q`` and ``q_target`` are views of one (C, n) array each): the MLP forward and
backward, Adam (torch's algorithm and defaults: betas 0.9/0.999, eps 1e-8, no weight decay, per
candidate its own step count) and the soft update. The online network's forward pass on ``s`` and on
``s'`` is one pass over the 2b rows (the ranges observed on the first b), the target network's
likewise. Every 64 steps Adam moments below 1e-30 in magnitude are flushed to 0, which keeps the
arrays free of slow subnormals and changes no update by more than 1e-22. Its products run on one
OpenBLAS thread (``emulator.blas``, `nestrelay bench blas`): a step's bits do not depend on the core
count. (The same step with autograd and ``torch.optim.Adam`` took 4.6x the time at batch 32 on the
preset's network, side by side on one core; the tests keep it as the reference the numpy step must
agree with.)

Observations are normalized by the agent's ``ObsNormalizer`` before they reach the network and before
they are stored (the buffer holds normalized observations); the candidates share it.

Symmetry augmentation (beyond the paper, ``symmetries``: feature permutations such as
``trainer.observation.phase_rotations``): every sampled transition is replaced, with equal probability, by
itself or one of its permuted copies, the same permutation for ``s`` and ``s'`` (raw values permuted,
then normalized and clipped again). A relay should answer a fault on phase a as it answers the same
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
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch

from emulator.blas import one_blas_thread
from trainer.buffers import ReplayBatch, ReplayBuffer
from trainer.networks import (
    ACT_QMAX,
    ACT_QMIN,
    ACT_ZP,
    QAT_AVERAGING,
    ObsNormalizer,
    QNetwork,
    act_scale,
    fake_quant,
    fake_quant_bias,
    weight_codes,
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
        self._grad = np.zeros((C, n_par), np.float32)
        self._link()
        self.buffers = [ReplayBuffer(cfg.buffer_size, self.n_obs) for _ in seeds]
        self.rngs = [np.random.default_rng(s) for s in seeds]
        self.transitions = np.zeros(C, np.int64)   # stored so far, per candidate
        self.updates = np.zeros(C, np.int64)       # gradient steps taken, per candidate
        self._calls = np.zeros(C, np.int64)
        self.last_target: np.ndarray | None = None   # (C, b) the targets of the last step
        self.lr = float(cfg.learning_rate)   # the Adam rate
        self._m = np.zeros((C, n_par), np.float32)
        self._v = np.zeros((C, n_par), np.float32)
        self._tmp = np.zeros((C, n_par), np.float32)
        b = cfg.batch_size
        self._x = np.zeros((C, 2 * b, self.n_obs), np.float32)   # [obs; next_obs] of each candidate's batch
        self._batch = {"actions": np.zeros((C, b), np.int64), "rewards": np.zeros((C, b), np.float32),
                       "dones": np.zeros((C, b), np.float32), "steps": np.ones((C, b), np.float32),
                       "teacher_actions": np.full((C, b), -1, np.int64)}
        self._cache_key = None

    # ---------------------------------------------------------------- memory layout
    def _link(self) -> None:
        """Point every candidate's networks at its rows of the stacked arrays (parameters and ranges)."""
        self._layers = _stacked_layers(self._flat, self.qs[0])
        self._layers_t = _stacked_layers(self._flat_t, self.qs[0])
        self._glayers = _stacked_layers(self._grad, self.qs[0])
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
        self._cache_key = None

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
        state["_batch"] = {k: v[one].copy() for k, v in self._batch.items()}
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

    def _weights(self, layers, amax) -> list[tuple]:
        """(W, b, s_out) per layer as the forward pass uses them, all (C, ...): with QAT the
        fake-quantized weights, the bias at its int32 rounding (float for a candidate whose input scale
        is not known yet) and each hidden output's scale (0: not observed, a plain ReLU; the last
        layer's None); without QAT the layers themselves and no scales."""
        if not self.cfg.qat:
            return [(w, b, None) for w, b in layers]
        out = []
        last = len(layers) - 1
        for i, (w, b) in enumerate(layers):
            code, s_w = weight_codes(w)
            s_x = np.full(self.n_cand, self._in_scale, np.float32) if i == 0 else _act_scales(amax[:, i - 1])
            s_out = None if i == last else _act_scales(amax[:, i])
            out.append((code * s_w[..., None], _round_bias(b, s_x, s_w), s_out))
        return out

    def _acting(self) -> list[tuple]:
        """``_weights`` of the online network, derived again only when its parameters or ranges changed."""
        key = self._cache_key
        if key is None or not (np.array_equal(key[0], self._flat) and np.array_equal(key[1], self._amax)):
            self._acting_layers = self._weights(self._layers, self._amax)
            self._cache_key = (self._flat.copy(), self._amax.copy())
        return self._acting_layers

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
        with one_blas_thread():
            return _mlp(self._acting(), x)[0][-1]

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
        self.buffers[c].add(o, act, rew, self.normalizer.apply(next_obs), done, steps, teacher_action)
        self.transitions[c] += o.shape[0]

    def augment(self, obs: np.ndarray, next_obs: np.ndarray, candidate: int = 0) -> None:
        """Symmetry augmentation of a sampled batch of normalized observations, in place (see the
        module docstring); draws one integer per row from ``candidate``'s generator."""
        if not self.symmetries:
            return
        pick = self.rngs[candidate].integers(0, len(self.symmetries) + 1, size=obs.shape[0])
        norm = self.normalizer
        for k, perm in enumerate(self.symmetries, start=1):
            rows = np.flatnonzero(pick == k)
            if len(rows):   # obs and next_obs in one pass
                both = norm.apply(norm.invert(np.concatenate([obs[rows], next_obs[rows]]))[:, perm])
                obs[rows], next_obs[rows] = both[:len(rows)], both[len(rows):]

    def train_step(self, batch: ReplayBatch) -> float:
        """One gradient step of a one-candidate agent on ``batch`` and a soft target update; returns the
        loss. The targets are kept in ``last_target`` ((1, b) float32)."""
        self._single("updates")
        x = np.concatenate([batch.obs.numpy(), batch.next_obs.numpy()])[None]
        cols = (batch.actions, batch.rewards, batch.dones, batch.steps, batch.teacher_actions)
        return float(self._step(x, *(t.numpy()[None] for t in cols), np.ones(1, bool))[0])

    def update(self, calls=1):
        """Train if due (see ``DQNConfig``): ``calls`` counts one call per stored transition (per
        candidate: an int or a (C,) array). Returns the last loss (one candidate: a float, or None when
        no step was taken; several: a (C,) array, NaN for a candidate that took none)."""
        c = self.cfg
        calls = np.broadcast_to(np.asarray(calls, np.int64), (self.n_cand,))
        due = (self._calls + calls) // c.train_every - self._calls // c.train_every   # calls due to train
        self._calls = self._calls + calls
        ready = self.transitions >= max(c.learning_starts, c.batch_size)
        n_steps = np.where(ready, due * c.gradient_steps, 0)
        losses = np.full(self.n_cand, np.nan)
        b = c.batch_size
        x, bt = self._x, self._batch
        for k in range(int(n_steps.max(initial=0))):
            active = k < n_steps
            for cand in np.flatnonzero(active):
                buf = self.buffers[cand]
                idx = buf.indices(self.rngs[cand], b, c.decision_share)
                np.take(buf.obs, idx, axis=0, out=x[cand, :b])
                np.take(buf.next_obs, idx, axis=0, out=x[cand, b:])
                self.augment(x[cand, :b], x[cand, b:], cand)
                for name in bt:
                    np.take(getattr(buf, name), idx, out=bt[name][cand])
            step = self._step(x, bt["actions"], bt["rewards"], bt["dones"], bt["steps"], bt["teacher_actions"], active)
            losses[active] = step[active]
        if self.n_cand == 1:
            return None if np.isnan(losses[0]) else float(losses[0])
        return losses

    # ---------------------------------------------------------------- the gradient step
    def _step(self, x: np.ndarray, actions: np.ndarray, rewards: np.ndarray, dones: np.ndarray,
              steps: np.ndarray, teacher_actions: np.ndarray, active: np.ndarray) -> np.ndarray:
        """One gradient step of the ``active`` candidates; x: (C, 2b, n_obs) = [obs; next_obs] (normalized),
        the rest (C, b). Returns the losses (C,) (the inactive candidates' are meaningless)."""
        with one_blas_thread():
            return self._np_step(x, actions, rewards, dones, steps, teacher_actions, active)

    def _np_step(self, x, actions, rewards, dones, steps, teacher_actions, active) -> np.ndarray:
        c = self.cfg
        C, b = x.shape[0], x.shape[1] // 2
        cand, rows = np.arange(C)[:, None], np.arange(b)[None, :]
        # online: one pass over [obs; next_obs], the ranges observed on obs first (module docstring)
        acts, masks, online = _train_pass(self._layers, x, self._amax, self._in_scale, b, active, self.cfg.qat)
        q_all, q_next_o = acts[-1][:, :b], acts[-1][:, b:]
        q_t = _mlp(self._weights(self._layers_t, self._amax_t), x)[0][-1]
        q_next_t = q_t[:, b:]
        if c.double_dqn:
            v_next = np.take_along_axis(q_next_t, q_next_o.argmax(axis=2)[..., None], axis=2)[..., 0]
        else:
            v_next = q_next_t.max(axis=2)
        y = rewards + np.float32(c.gamma) ** steps * (np.float32(1.0) - dones) * v_next
        if c.action_gap_alpha:
            q_s = q_t[:, :b]
            y = y - np.float32(c.action_gap_alpha) * (q_s.max(axis=2) - q_s[cand, rows, actions])
        diff = q_all[cand, rows, actions] - y
        loss = np.einsum("cb,cb->c", diff, diff, dtype=np.float64) / b
        # backward of mean((q - y)^2) through the online network (the first b rows only)
        delta = np.zeros((C, b, self.n_act), dtype=np.float32)
        delta[cand, rows, actions] = diff * np.float32(2.0 / b)
        if c.teacher_weight:
            lc, lr = np.nonzero(teacher_actions >= 0)
            if len(lc):   # large-margin loss: d/dQ = +lam/b at the margin-augmented argmax, -lam/b at a_E
                q_l, a_e = q_all[lc, lr], teacher_actions[lc, lr]
                k = np.arange(len(lc))
                aug = q_l + np.float32(c.teacher_margin)
                aug[k, a_e] = q_l[k, a_e]
                a_max = aug.argmax(axis=1)
                excess = aug[k, a_max] - q_l[k, a_e]
                loss += c.teacher_weight * np.bincount(lc, excess.astype(np.float64), minlength=C) / b
                w = np.float32(c.teacher_weight / b)
                delta[lc, lr, a_max] += w
                delta[lc, lr, a_e] -= w
        n_layers = len(online)
        grads = self._glayers
        for i in range(n_layers - 1, -1, -1):
            w = online[i][0]   # with QAT the fake-quantized weights (straight through to the float ones)
            gw, gb = grads[i]
            inp = x[:, :b] if i == 0 else acts[i - 1][:, :b]
            np.matmul(delta.transpose(0, 2, 1), inp, out=gw)
            np.sum(delta, axis=1, out=gb)
            if i > 0:
                delta = delta @ w
                # ReLU derivative (inp is the ReLU output), or the fake quantizer's straight-through mask
                delta *= inp > 0 if masks[i - 1] is None else masks[i - 1]
        for part in ([slice(None)] if active.all() else [slice(k, k + 1) for k in np.flatnonzero(active)]):
            self._adam(part)
            self._amax_t[part] = self._amax[part]   # the target network takes the online ranges
            self.updates[part] += 1
        self.last_target = y
        return loss

    def _adam(self, part: slice) -> None:
        """One Adam step and the soft target update of the candidates ``part`` (a slice: views)."""
        c = self.cfg
        p, g, m, v, tmp = self._flat[part], self._grad[part], self._m[part], self._v[part], self._tmp[part]
        beta1, beta2, eps = 0.9, 0.999, 1e-8
        step = self.updates[part] + 1
        # m <- lerp(m, g, 1 - beta1); v <- beta2 v + (1 - beta2) g^2   (torch.optim.Adam)
        np.subtract(g, m, out=tmp)
        tmp *= np.float32(1.0 - beta1)
        m += tmp
        v *= np.float32(beta2)
        np.multiply(g, g, out=tmp)
        tmp *= np.float32(1.0 - beta2)
        v += tmp
        bc1 = 1.0 - beta1 ** step.astype(np.float64)
        bc2_sqrt = np.sqrt(1.0 - beta2 ** step.astype(np.float64))
        np.sqrt(v, out=tmp)
        tmp /= bc2_sqrt.astype(np.float32)[:, None]
        tmp += np.float32(eps)
        np.divide(m, tmp, out=tmp)
        tmp *= (self.lr / bc1).astype(np.float32)[:, None]
        p -= tmp
        for k in np.flatnonzero(step % 64 == 0):   # flush tiny moments (see the module docstring)
            m[k][np.abs(m[k]) < 1e-30] = 0.0
            v[k][v[k] < 1e-30] = 0.0
        # soft target update: t <- t + tau (p - t)
        t = self._flat_t[part]
        np.subtract(p, t, out=tmp)
        tmp *= np.float32(c.tau)
        t += tmp


def _params_of(net: QNetwork) -> np.ndarray:
    """``net``'s parameters as one flat float32 array (``net.parameters()`` order)."""
    return np.concatenate([p.detach().numpy().ravel() for p in net.parameters()]).astype(np.float32)


def _stacked_layers(flat: np.ndarray, net: QNetwork) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(W (C, out, in), b (C, out))] per Linear: views of ``flat`` (C, n) laid out like ``net.parameters()``."""
    views, off = [], 0
    for prm in net.parameters():
        n = prm.numel()
        views.append(flat[:, off:off + n].reshape((flat.shape[0], *prm.shape)))
        off += n
    return list(zip(views[0::2], views[1::2], strict=True))


def _act_scales(a_max: np.ndarray) -> np.ndarray:
    """Per candidate the int8 scale of a hidden output range (``act_scale``; 0 where not observed)."""
    return np.where(a_max > 0, act_scale(a_max), np.float32(0.0)).astype(np.float32)


def _round_bias(b: np.ndarray, s_x: np.ndarray, s_w: np.ndarray) -> np.ndarray:
    """Biases (C, out) at their int32 rounding (``fake_quant_bias``) from each candidate's input scale
    ``s_x`` (C,) and weight scales ``s_w`` (C, out); float where ``s_x`` is 0 (not known yet)."""
    known = s_x > 0
    if known.all():
        return fake_quant_bias(b, s_x[:, None], s_w)
    out = np.array(b, np.float32)
    if known.any():
        out[known] = fake_quant_bias(b[known], s_x[known][:, None], s_w[known])
    return out


def _activate(h: np.ndarray, s: np.ndarray | None, mask: bool):
    """A hidden layer's output (C, M, out) in place of its pre-activation ``h``: fake-quantized at the
    candidate's scale ``s`` (C,) (trainer.networks.fake_quant), a ReLU where ``s`` is 0 or None.
    Returns (output, the straight-through mask or None: ``output > 0``)."""
    if s is None or not s.any():
        np.maximum(h, 0.0, out=h)
        return h, None
    s3 = s[:, None, None]
    if s.all():
        return fake_quant(h, s3, ACT_ZP, ACT_QMIN, ACT_QMAX, mask=mask) if mask else \
            (fake_quant(h, s3, ACT_ZP, ACT_QMIN, ACT_QMAX), None)
    q = fake_quant(h, np.where(s3 > 0, s3, np.float32(1.0)), ACT_ZP, ACT_QMIN, ACT_QMAX, mask=mask)
    q, inside = q if mask else (q, None)
    relu = np.maximum(h, 0.0)
    out = np.where(s3 > 0, q, relu)
    return out, (np.where(s3 > 0, inside, relu > 0) if mask else None)


def _mlp(layers, x: np.ndarray) -> tuple[list[np.ndarray], list]:
    """Forward pass of (C, M, n_obs) through ``layers`` [(W, b, s_out)] (``DQNAgent._weights``); returns
    every layer's output (C, M, .) and the hidden layers' masks (None: the backward uses ``output > 0``)."""
    outs, masks = [], []
    h = x
    for w, b, s in layers:
        h = h @ w.transpose(0, 2, 1)
        h += b[:, None, :]
        if len(outs) < len(layers) - 1:
            h, _ = _activate(h, s, False)
            masks.append(None)
        outs.append(h)
    return outs, masks


def _train_pass(layers, x: np.ndarray, a_max: np.ndarray, in_scale, b: int, active: np.ndarray, qat: bool):
    """The online network's gradient pass over x (C, 2b, n_obs): with QAT each hidden layer's range is
    first updated (``observe_max``, the active candidates only) with its maximum over the first ``b``
    rows (the batch's observations), then its output fake-quantized with it, and the next layer's bias
    rounded at that scale. Returns (outputs, straight-through masks of the first b rows or None, the
    layers used [(W, b, s_out)])."""
    if not qat:
        used = [(w, bb, None) for w, bb in layers]
        outs, masks = _mlp(used, x)
        return outs, masks, used
    outs, masks, used = [], [], []
    h = x
    last = len(layers) - 1
    s_x = np.full(x.shape[0], np.float32(in_scale), np.float32)
    for i, (w, bias) in enumerate(layers):
        code, s_w = weight_codes(w)
        w_fq = code * s_w[..., None]
        b_fq = _round_bias(bias, s_x, s_w)
        h = h @ w_fq.transpose(0, 2, 1)
        h += b_fq[:, None, :]
        s = None
        if i < last:
            _observe_max(a_max, i, h[:, :b].max(axis=(1, 2)), active)
            s = _act_scales(a_max[:, i])
            h, inside = _activate(h, s, True)
            masks.append(None if inside is None else inside[:, :b])
            s_x = s
        used.append((w_fq, b_fq, s))
        outs.append(h)
    return outs, masks, used


def _observe_max(a_max: np.ndarray, i: int, batch_max: np.ndarray, active: np.ndarray) -> None:
    """trainer.networks.observe_max for the ``active`` candidates: layer ``i``'s range (C, L) takes the
    first maximum as it is, then ``a <- a + 0.01 (max(batch_max, 0) - a)`` in float32."""
    m = np.maximum(batch_max.astype(np.float32), np.float32(0.0))
    a = a_max[:, i]
    new = np.where(a == 0, m, a + QAT_AVERAGING * (m - a))
    a_max[:, i] = np.where(active, new, a)
