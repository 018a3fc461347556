"""Double DQN for one relay (CleanRL / SB3 style), the paper's Table IV.

``DQNAgent`` owns an online and a target ``QNetwork``, an Adam optimizer, a ``ReplayBuffer`` and a
numpy generator for minibatch sampling. The trainer drives it::

    a = agent.act(obs, agent.epsilon(episode), rng)      # batched epsilon-greedy
    ... step the environments ...
    agent.observe(obs, a, r, next_obs, terminated)       # terminated = the relay tripped
    loss = agent.update()                                # None until learning starts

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
- with ``expert_weight = lam > 0`` (beyond the paper: the large-margin loss of DQfD, Hester et al.
  2018, "Deep Q-learning from demonstrations"), transitions stored with an expert's action ``a_E``
  (``observe(..., expert=)``; -1: none) add ``lam / b * sum (max_a [Q_online(s, a) + l (a != a_E)]
  - Q_online(s, a_E))`` over the batch's labelled rows, ``l = expert_margin``: the expert's action
  must lead every other by ``l`` in Q, while the TD term keeps the values consistent with the reward;
- with ``decision_share = s > 0`` (beyond the paper), a share ``s`` of each minibatch is drawn from
  the buffer's decision states, the transitions whose expert label arms or resets
  (``ReplayBuffer.indices``); the rest, and every minibatch with ``s = 0``, uniformly;
- with ``mistake_share = m > 0`` (beyond the paper), a further share ``m`` from the learner's recent
  mistakes: the last ``mistake_memory`` labelled transitions whose greedy action, when they were
  stored, was not the expert's (the network acting at that step; exploration aside), so the states
  the learner still gets wrong come back until it gets them right;
- soft target update after every gradient step: ``theta_target <- theta_target + tau (theta - theta_target)``;
- with ``weight_ema = d > 0`` (beyond the paper: an exponential moving average of the weights, after
  Polyak-Ruppert averaging), an average of the online weights updated after every gradient step,
  ``theta_avg <- theta_avg + (1 - d_n) (theta - theta_avg)``, ``d_n = min(d, (1 + n) / (10 + n))`` at
  the n-th step (the short start forgets the initial weights); ``average_snapshot`` gives it as a
  ``snapshot``. It never acts or bootstraps while training: the trainer validates and keeps it
  (``trainer.nested``). The activation ranges are the online network's.

Observations are normalized by the agent's ``ObsNormalizer`` before they reach the network and before
they are stored (the buffer holds normalized observations).

Symmetry augmentation (beyond the paper, ``symmetries``: feature permutations such as
``trainer.relay.phase_rotations``): every sampled transition is replaced, with equal probability, by
itself or one of its permuted copies, the same permutation for ``s`` and ``s'`` (raw values permuted,
then normalized and clipped again). A relay should answer a fault on phase a as it answers the same
fault on phase b; without it a policy can be blind to one phase's faults. On an unbalanced feeder,
though, the phases a fault involves also tell where it is (laterals carry different phases), and the
rotation erases that cue: the presets leave it off.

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
would start it from 0, unquantized, for ~1 / tau steps).

Exploration schedule (``epsilon(episode)``, episode counted from 0): linear in episodes from
``eps_start`` at episode 0 to ``eps_end`` at episode ``eps_decay_episodes``, constant ``eps_end`` after
(``eps_decay_episodes = 0``: ``eps_end`` throughout).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import numpy as np
import torch
import torch.nn.functional as F

from emulator.blas import one_blas_thread
from trainer.buffers import ReplayBatch, ReplayBuffer
from trainer.networks import (
    ACT_QMAX,
    ACT_QMIN,
    ACT_ZP,
    ObsNormalizer,
    QNetwork,
    act_scale,
    fake_quant,
    fake_quant_bias,
    layer_in_scales,
    observe_max,
    weight_codes,
)


@dataclass(frozen=True)
class DQNConfig:
    """Double DQN hyperparameters (``configs/paper.toml`` [dqn]; Table IV of the paper)."""

    hidden: tuple[int, ...] = (128, 64)
    """Hidden layer widths of the MLP (ReLU after each)."""
    buffer_size: int = 10000
    """Replay buffer capacity in transitions (oldest overwritten)."""
    batch_size: int = 32
    """Minibatch size of each gradient step (uniform sampling with replacement)."""
    tau: float = 0.005
    """Soft target update rate, applied after every gradient step (1.0 = hard copy)."""
    learning_rate: float = 0.0005
    """Adam learning rate (at episode 0 of the schedule below)."""
    lr_end: float = 0.0005
    """Adam learning rate from episode ``lr_decay_episodes`` on (beyond the paper: its rate is
    constant). A stage's policy keeps moving at a constant rate, so its greedy decisions flip from one
    validation check to the next; a decaying rate lets it settle."""
    lr_decay_episodes: int = 0
    """Episodes of the linear decay from ``learning_rate`` to ``lr_end`` (0: ``learning_rate``
    throughout, the paper)."""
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
    expert_weight: float = 0.0
    """Weight lambda of the large-margin loss on expert-labelled transitions (0: off, the paper's
    loss; see the module docstring)."""
    expert_margin: float = 0.0
    """The margin l (Q units) by which the expert's action must lead every other action."""
    decision_share: float = 0.0
    """Share of each minibatch drawn from the buffer's decision states, the transitions whose expert
    label arms or resets (beyond the paper; 0: uniform sampling; ``ReplayBuffer.indices``). The
    states that decide coordination are a few percent of a stage's transitions."""
    mistake_share: float = 0.0
    """Share of each minibatch drawn from the learner's recent mistakes (beyond the paper; 0: off;
    see the module docstring). A rare state where the network disagrees with its teacher (a decaying
    offset's swing under a held voltage, a fault near the pickup) is one transition among the
    buffer's 100,000 and is drawn about once; a mistake costs the episode. Measured worse than 0 on
    two seeds of the paper preset (docs/relay_agent.md section 9); the presets keep 0."""
    mistake_memory: int = 2000
    """Mistakes kept for ``mistake_share`` (the most recent; older ones the network has since seen
    corrected drop out)."""
    weight_ema: float = 0.0
    """Decay per gradient step of the online weights' moving average (beyond the paper; 0: off; see the
    module docstring). A constant-rate learner's greedy decisions flip from one validation check to the
    next; the average of its recent weights is a steadier network than any one of them, but on the
    paper preset it measured worse than the best validated online network, or level, on two seeds at
    0.9998 and 0.999 (docs/relay_agent.md section 9); the presets keep 0."""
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
                        ("lr_decay_episodes", 0), ("train_every", 1), ("gradient_steps", 1), ("n_step", 1),
                        ("mistake_memory", 1)):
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
        for key in ("learning_rate", "lr_end"):
            if not num(key) > 0:
                raise ValueError(f"[dqn] {key} must be > 0, got {getattr(self, key)!r}")
        if not 0 <= num("gamma") <= 1:
            raise ValueError(f"[dqn] gamma must be in [0, 1], got {self.gamma!r}")
        for key in ("eps_start", "eps_end"):
            if not 0 <= num(key) <= 1:
                raise ValueError(f"[dqn] {key} must be in [0, 1], got {getattr(self, key)!r}")
        for key in ("expert_weight", "expert_margin"):
            if not num(key) >= 0:
                raise ValueError(f"[dqn] {key} must be >= 0, got {getattr(self, key)!r}")
        if not 0 <= num("decision_share") <= 1:
            raise ValueError(f"[dqn] decision_share must be in [0, 1], got {self.decision_share!r}")
        if not 0 <= num("mistake_share") <= 1 - self.decision_share:
            raise ValueError(f"[dqn] mistake_share must be in [0, 1 - decision_share], got {self.mistake_share!r}")
        if not 0 <= num("weight_ema") < 1:
            raise ValueError(f"[dqn] weight_ema must be in [0, 1), got {self.weight_ema!r}")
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
    """Double DQN learner and epsilon-greedy actor for one relay.

    ``seed`` fixes the network initialization (without touching torch's global generator) and the
    minibatch sampling generator. ``normalizer`` defaults to the identity.

    ``backend`` selects how ``train_step`` computes the gradient step:

    - ``"numpy"`` (default, fast): the MLP forward/backward, Adam (torch's algorithm and defaults:
      betas 0.9/0.999, eps 1e-8, no weight decay) and the soft update written out in float32 numpy on
      the networks' own parameter memory (the parameters of ``q`` and ``q_target`` are views of flat
      arrays), about 5x less overhead per call than autograd at batch 32. Every 64 steps Adam moments
      below 1e-30 in magnitude are flushed to 0, which keeps the arrays free of slow subnormals and
      changes no update by more than 1e-22. Its products run on one OpenBLAS thread
      (``emulator.blas``, `nestrelay bench blas`): a step's bits do not depend on the core count.
    - ``"torch"``: the same step with autograd and ``torch.optim.Adam`` (the reference; the tests
      check that both agree).
    """

    def __init__(self, cfg: DQNConfig, n_obs: int = 26, n_act: int = 11, seed: int = 0,
                 normalizer: ObsNormalizer | None = None, backend: str = "numpy", symmetries=()):
        if backend not in ("numpy", "torch"):
            raise ValueError(f"backend must be 'numpy' or 'torch', got {backend!r}")
        self.symmetries = [np.asarray(p, dtype=np.int64) for p in symmetries]
        if any(sorted(p.tolist()) != list(range(n_obs)) for p in self.symmetries):
            raise ValueError(f"symmetries must be permutations of the {n_obs} features")
        self.cfg = cfg
        self.backend = backend
        self.n_obs, self.n_act = int(n_obs), int(n_act)
        self.normalizer = normalizer if normalizer is not None else ObsNormalizer.identity(self.n_obs)
        if self.normalizer.n_obs != self.n_obs:
            raise ValueError(f"normalizer has {self.normalizer.n_obs} features, expected {self.n_obs}")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.q = QNetwork(self.n_obs, self.n_act, cfg.hidden, qat=cfg.qat)
            self.q_target = QNetwork(self.n_obs, self.n_act, cfg.hidden, qat=cfg.qat)
        if cfg.qat:   # the first layer's bias rounds at the input grid's scale (0: no grid, float bias)
            self.q.in_scale.fill_(float(self.normalizer.step))
        self.q_target.load_state_dict(self.q.state_dict())
        self.q_target.requires_grad_(False)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.n_obs, cfg.mistake_memory if cfg.mistake_share else 0)
        self.rng = np.random.default_rng(seed)
        self.n_transitions = 0  # stored so far
        self.n_updates = 0  # gradient steps taken
        self._calls = 0
        self.last_target: torch.Tensor | None = None
        self.lr = float(cfg.learning_rate)   # the Adam rate now (``set_episode``)
        if backend == "torch":
            self.optimizer = torch.optim.Adam(self.q.parameters(), lr=cfg.learning_rate)
            self._online_params = list(self.q.parameters())
            self._target_params = list(self.q_target.parameters())
        else:
            self.optimizer = None
            self._flat, self._layers = _flatten_params(self.q)
            self._flat_t, self._layers_t = _flatten_params(self.q_target)
            self._grad = np.zeros_like(self._flat)
            _, self._glayers = _views(self._grad, self.q)
            self._m = np.zeros_like(self._flat)
            self._v = np.zeros_like(self._flat)
            self._tmp = np.zeros_like(self._flat)
            self._x = np.empty((2 * cfg.batch_size, self.n_obs), dtype=np.float32)
            self._rows = np.arange(cfg.batch_size)
            self._link_ranges()
        # the online weights' moving average (weight_ema), laid out like the online parameters
        self._avg = [p.detach().clone() for p in self.q.parameters()] if cfg.weight_ema else None

    def __setstate__(self, state):
        # copy.deepcopy / pickle copy the torch parameters and the flat arrays separately: relink the
        # copy's parameters to its own flat arrays (numpy backend), keeping values and Adam state.
        self.__dict__.update(state)
        if self.backend == "numpy":
            self._flat, self._layers = _flatten_params(self.q)
            self._flat_t, self._layers_t = _flatten_params(self.q_target)
            _, self._glayers = _views(self._grad, self.q)
            self._link_ranges()

    def _link_ranges(self) -> None:
        """numpy views of the networks' activation ranges (None without QAT)."""
        qat = self.cfg.qat
        self._amax = self.q.act_max.numpy() if qat else None
        self._amax_t = self.q_target.act_max.numpy() if qat else None
        self._in_scale = np.float32(self.q.in_scale.item()) if qat else np.float32(0.0)

    def _weights(self, layers):
        """The layers the forward pass uses: with QAT (fake-quantized weights, float bias, weight scales)
        per layer, ``_mlp`` rounds the bias once the layer's input scale is known; else ``layers`` itself."""
        if not self.cfg.qat:
            return layers
        return [(code * s_w[:, None], b, s_w) for (w, b) in layers for code, s_w in (weight_codes(w),)]

    # ---------------------------------------------------------------- acting
    def epsilon(self, episode: int) -> float:
        """Linear decay: ``eps_start`` at episode 0 to ``eps_end`` at ``eps_decay_episodes``, then flat."""
        c = self.cfg
        if c.eps_decay_episodes == 0:
            return float(c.eps_end)
        frac = min(max(episode, 0) / c.eps_decay_episodes, 1.0)
        return float(c.eps_start + (c.eps_end - c.eps_start) * frac)

    def set_episode(self, episode: int) -> float:
        """Set the learning rate for ``episode`` (linear decay: ``learning_rate`` at episode 0 to
        ``lr_end`` at ``lr_decay_episodes``, then flat; without a decay, ``learning_rate``); returns it."""
        c = self.cfg
        frac = min(max(episode, 0) / c.lr_decay_episodes, 1.0) if c.lr_decay_episodes else 0.0
        self.lr = float(c.learning_rate + (c.lr_end - c.learning_rate) * frac)
        if self.optimizer is not None:
            for group in self.optimizer.param_groups:
                group["lr"] = self.lr
        return self.lr

    def q_values(self, obs) -> np.ndarray:
        """Q values (B, n_act) float32 of raw observations (B, n_obs)."""
        return self._q(self.normalizer.apply(obs).reshape(-1, self.n_obs))

    def _q(self, x: np.ndarray) -> np.ndarray:
        """Q values (B, n_act) float32 of normalized observations (B, n_obs)."""
        if self.backend == "numpy":
            with one_blas_thread():
                return _mlp(self._weights(self._layers), x, self._amax, in_scale=self._in_scale)[0][-1]
        with torch.inference_mode():
            return self.q(torch.from_numpy(x)).numpy()

    def snapshot(self) -> dict:
        """A copy of the online network's parameters (``restore`` puts them back)."""
        return {k: v.detach().clone() for k, v in self.q.state_dict().items()}

    def average_snapshot(self) -> dict:
        """A ``snapshot`` with the weights' moving average (``weight_ema``) in place of the online weights."""
        if self._avg is None:
            raise ValueError("average_snapshot needs [dqn] weight_ema > 0")
        snap = self.snapshot()
        for (name, _), avg in zip(self.q.named_parameters(), self._avg, strict=True):
            snap[name] = avg.clone()
        return snap

    def _average(self) -> None:
        """One step of the weights' moving average (after a gradient step; module docstring)."""
        if self._avg is not None:
            d = min(self.cfg.weight_ema, (1 + self.n_updates) / (10 + self.n_updates))
            with torch.no_grad():
                torch._foreach_lerp_(self._avg, list(self.q.parameters()), 1.0 - d)

    def restore(self, snap: dict) -> None:
        """Load a ``snapshot`` into the online network in place (the numpy backend's views stay)."""
        with torch.no_grad():
            for k, p in self.q.state_dict().items():
                p.copy_(snap[k])

    def greedy(self, obs) -> np.ndarray:
        """Greedy actions (B,) int64 (lowest index on ties)."""
        return self.q_values(obs).argmax(axis=1)

    def act(self, obs, epsilon: float, rng: np.random.Generator) -> np.ndarray:
        """Epsilon-greedy actions (B,) int64; draws B uniforms and B random actions from ``rng``."""
        a = self.greedy(obs)
        explore = rng.random(a.shape[0]) < epsilon
        rand = rng.integers(0, self.n_act, size=a.shape[0])
        return np.where(explore, rand, a)

    # ---------------------------------------------------------------- learning
    def observe(self, obs, act, rew, next_obs, done, steps=1, expert=-1) -> None:
        """Store a transition or a batch of them (``done``: terminal, no bootstrap; ``steps``: the
        transitions' length k, bootstrapped with gamma^k; ``expert``: an expert's action in ``obs``,
        the large-margin loss's label, -1 for none)."""
        o = self.normalizer.apply(obs).reshape(-1, self.n_obs)
        mistake = None
        if self.cfg.mistake_share:
            e = np.broadcast_to(np.asarray(expert, dtype=np.int64).reshape(-1), (o.shape[0],))
            mistake = (e >= 0) & (self._q(o).argmax(axis=1) != e)
        self.buffer.add(o, act, rew, self.normalizer.apply(next_obs), done, steps, expert, mistake)
        self.n_transitions += o.shape[0]

    def augment(self, obs: np.ndarray, next_obs: np.ndarray) -> None:
        """Symmetry augmentation of a sampled batch of normalized observations, in place (see the
        module docstring); draws one integer per row from the agent's generator."""
        if not self.symmetries:
            return
        pick = self.rng.integers(0, len(self.symmetries) + 1, size=obs.shape[0])
        norm = self.normalizer
        for k, perm in enumerate(self.symmetries, start=1):
            rows = np.flatnonzero(pick == k)
            if len(rows):
                for x in (obs, next_obs):
                    x[rows] = norm.apply(norm.invert(x[rows])[:, perm])

    def td_target(self, batch: ReplayBatch) -> torch.Tensor:
        """The regression target (b,) of a batch (normalized observations), with torch, no gradient."""
        with torch.no_grad():
            q_next_t = self.q_target(batch.next_obs)
            if self.cfg.double_dqn:
                a_star = self.q(batch.next_obs).argmax(dim=1, keepdim=True)
                v_next = q_next_t.gather(1, a_star).squeeze(1)
            else:
                v_next = q_next_t.max(dim=1).values
            y = batch.rewards + self.cfg.gamma ** batch.steps * (1.0 - batch.dones) * v_next
            if self.cfg.action_gap_alpha:
                q_t = self.q_target(batch.obs)
                gap = q_t.max(dim=1).values - q_t.gather(1, batch.actions.unsqueeze(1)).squeeze(1)
                y = y - self.cfg.action_gap_alpha * gap
            return y

    def train_step(self, batch: ReplayBatch) -> float:
        """One gradient step on ``batch`` and a soft target update; returns the loss.

        The target used is kept in ``last_target`` (a (b,) float32 tensor).
        """
        if self.backend == "numpy":
            b = batch.obs.shape[0]
            x = self._x if b == self.cfg.batch_size else np.empty((2 * b, self.n_obs), np.float32)
            x[:b] = batch.obs.numpy()
            x[b:] = batch.next_obs.numpy()
            with one_blas_thread():
                return self._np_step(x, batch.actions.numpy(), batch.rewards.numpy(), batch.dones.numpy(),
                                     batch.steps.numpy(), batch.experts.numpy())
        q_all = self.q(batch.obs, observe=True)   # first: it updates the QAT ranges (module docstring)
        y = self.td_target(batch)
        loss = F.mse_loss(q_all.gather(1, batch.actions.unsqueeze(1)).squeeze(1), y)
        labelled = batch.experts >= 0
        if self.cfg.expert_weight and labelled.any():
            q_l, a_e = q_all[labelled], batch.experts[labelled]
            margin = torch.full_like(q_l, float(self.cfg.expert_margin))
            margin.scatter_(1, a_e.unsqueeze(1), 0.0)
            excess = (q_l + margin).max(dim=1).values - q_l.gather(1, a_e.unsqueeze(1)).squeeze(1)
            loss = loss + self.cfg.expert_weight * excess.sum() / q_all.shape[0]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._online_params, self.cfg.tau)
            if self.cfg.qat:
                self.q_target.act_max.copy_(self.q.act_max)
        self._average()
        self.last_target = y
        self.n_updates += 1
        return loss.item()

    def update(self) -> float | None:
        """Train if due (see ``DQNConfig``); returns the last loss, or None when no step was taken."""
        self._calls += 1
        c = self.cfg
        if self.n_transitions < max(c.learning_starts, c.batch_size) or self._calls % c.train_every:
            return None
        loss = None
        for _ in range(c.gradient_steps):
            if self.backend == "numpy":
                buf = self.buffer
                idx = buf.indices(self.rng, c.batch_size, c.decision_share, c.mistake_share)
                x = self._x
                np.take(buf.obs, idx, axis=0, out=x[: c.batch_size])
                np.take(buf.next_obs, idx, axis=0, out=x[c.batch_size:])
                self.augment(x[: c.batch_size], x[c.batch_size:])
                loss = self._np_step(x, buf.actions[idx], buf.rewards[idx], buf.dones[idx], buf.steps[idx],
                                     buf.experts[idx])
            else:
                batch = self.buffer.sample(self.rng, c.batch_size, c.decision_share,   # a copy, own rows
                                           c.mistake_share)
                self.augment(batch.obs.numpy(), batch.next_obs.numpy())
                loss = self.train_step(batch)
        return loss

    # ---------------------------------------------------------------- numpy backend
    def _np_step(self, x: np.ndarray, actions: np.ndarray, rewards: np.ndarray, dones: np.ndarray,
                 steps: np.ndarray, experts: np.ndarray) -> float:
        """x: (2b, n_obs) = [obs; next_obs] (normalized)."""
        c = self.cfg
        b = x.shape[0] // 2
        rows = self._rows if b == c.batch_size else np.arange(b)
        # three separate (b, .) forward passes rather than one (2b, .): keeps every matmul at batch 32
        # under OpenBLAS's multithreading threshold (threads cost more than they save at this size)
        online, target = self._weights(self._layers), self._weights(self._layers_t)
        # first: it updates the QAT ranges
        acts, masks = _mlp(online, x[:b], self._amax, train=True, in_scale=self._in_scale)
        q_all = acts[-1]
        q_next_t = _mlp(target, x[b:], self._amax_t, in_scale=self._in_scale)[0][-1]
        if c.double_dqn:
            a_next = _mlp(online, x[b:], self._amax, in_scale=self._in_scale)[0][-1].argmax(axis=1)
            v_next = q_next_t[rows, a_next]
        else:
            v_next = q_next_t.max(axis=1)
        y = rewards + np.float32(c.gamma) ** steps * (np.float32(1.0) - dones) * v_next
        if c.action_gap_alpha:
            q_t = _mlp(target, x[:b], self._amax_t, in_scale=self._in_scale)[0][-1]
            y = y - np.float32(c.action_gap_alpha) * (q_t.max(axis=1) - q_t[rows, actions])
        diff = q_all[rows, actions] - y
        loss = float(diff @ diff) / b
        # backward of mean((q - y)^2) through the online network (first b rows only)
        delta = np.zeros((b, self.n_act), dtype=np.float32)
        delta[rows, actions] = diff * np.float32(2.0 / b)
        if c.expert_weight:
            lab = np.flatnonzero(experts >= 0)
            if len(lab):   # large-margin loss: d/dQ = +lam/b at the margin-augmented argmax, -lam/b at a_E
                a_e = experts[lab]
                aug = q_all[lab] + np.float32(c.expert_margin)
                aug[np.arange(len(lab)), a_e] -= np.float32(c.expert_margin)
                a_max = aug.argmax(axis=1)
                excess = aug[np.arange(len(lab)), a_max] - q_all[lab, a_e]
                loss += c.expert_weight * float(excess.sum()) / b
                w = np.float32(c.expert_weight / b)
                np.add.at(delta, (lab, a_max), w)
                np.add.at(delta, (lab, a_e), -w)
        n_layers = len(online)
        for i in range(n_layers - 1, -1, -1):
            w = online[i][0]   # with QAT the fake-quantized weights (straight through to the float ones)
            gw, gb = self._glayers[i]
            inp = x[:b] if i == 0 else acts[i - 1]
            np.matmul(delta.T, inp, out=gw)
            np.sum(delta, axis=0, out=gb)
            if i > 0:
                delta = delta @ w
                # ReLU derivative (inp is the ReLU output), or the fake quantizer's straight-through mask
                delta *= inp > 0 if masks[i - 1] is None else masks[i - 1]
        self._adam()
        if self._amax is not None:
            self._amax_t[...] = self._amax   # the target network takes the online ranges
        self._average()
        self.last_target = torch.from_numpy(y)
        self.n_updates += 1
        return loss

    def _adam(self) -> None:
        c = self.cfg
        p, g, m, v, tmp = self._flat, self._grad, self._m, self._v, self._tmp
        beta1, beta2, eps = 0.9, 0.999, 1e-8
        step = self.n_updates + 1
        # m <- lerp(m, g, 1 - beta1); v <- beta2 v + (1 - beta2) g^2   (torch.optim.Adam)
        np.subtract(g, m, out=tmp)
        tmp *= np.float32(1.0 - beta1)
        m += tmp
        v *= np.float32(beta2)
        np.multiply(g, g, out=tmp)
        tmp *= np.float32(1.0 - beta2)
        v += tmp
        bc1 = 1.0 - beta1**step
        bc2_sqrt = math.sqrt(1.0 - beta2**step)
        np.sqrt(v, out=tmp)
        tmp /= np.float32(bc2_sqrt)
        tmp += np.float32(eps)
        np.divide(m, tmp, out=tmp)
        tmp *= np.float32(self.lr / bc1)
        p -= tmp
        if step % 64 == 0:  # flush tiny moments (see class docstring)
            m[np.abs(m) < 1e-30] = 0.0
            v[v < 1e-30] = 0.0
        # soft target update: t <- t + tau (p - t)
        np.subtract(p, self._flat_t, out=tmp)
        tmp *= np.float32(c.tau)
        self._flat_t += tmp


def _views(flat: np.ndarray, net: QNetwork):
    """(param views, [(W, b) per Linear]) of ``flat`` laid out like ``net.parameters()``."""
    views, off = [], 0
    for prm in net.parameters():
        n = prm.numel()
        views.append(flat[off:off + n].reshape(tuple(prm.shape)))
        off += n
    return views, list(zip(views[0::2], views[1::2], strict=True))


def _flatten_params(net: QNetwork):
    """Move ``net``'s parameters into one flat float32 array; returns (flat, [(W, b)])."""
    n = sum(p.numel() for p in net.parameters())
    flat = np.empty(n, dtype=np.float32)
    views, layers = _views(flat, net)
    with torch.no_grad():
        for prm, view in zip(net.parameters(), views, strict=True):
            view[...] = prm.detach().numpy()
            prm.data = torch.from_numpy(view)
    return flat, layers


def _mlp(layers, x: np.ndarray, a_max: np.ndarray | None = None, train: bool = False,
         in_scale: float = 0.0) -> tuple[list[np.ndarray], list[np.ndarray | None]]:
    """Forward pass; returns (every layer's output, one gradient mask per hidden layer). ``a_max`` None:
    ReLU after all but the last layer (mask None: the backward uses ``output > 0``). With ``a_max`` (QAT,
    the hidden layers' ranges, a view of ``QNetwork.act_max``) each hidden output is fake-quantized
    (trainer.networks.fake_quant), or where ``a_max`` is still 0 passed through a ReLU; ``train`` (the
    gradient pass) first updates ``a_max`` with this batch (trainer.networks.observe_max) and returns the
    straight-through masks. QAT layers are (w_fq, b, s_w) (``DQNAgent._weights``): the bias is rounded
    at its int32 scale (trainer.networks.fake_quant_bias) from the layer's input scale, ``in_scale`` for
    the first layer, the previous output's (this pass's range) for the others."""
    outs, masks = [], []
    h = x
    last = len(layers) - 1
    for i, (w, b, *s_w) in enumerate(layers):
        if a_max is not None:
            b = fake_quant_bias(b, layer_in_scales(in_scale, a_max)[i], s_w[0])
        h = h @ w.T
        h += b
        if i < last:
            if a_max is not None and train:
                observe_max(a_max, i, h.max())
            if a_max is not None and a_max[i] > 0:
                q = fake_quant(h, act_scale(a_max[i]), ACT_ZP, ACT_QMIN, ACT_QMAX, mask=train)
                h, mask = q if train else (q, None)
            else:
                np.maximum(h, 0.0, out=h)
                mask = None
            masks.append(mask)
        outs.append(h)
    return outs, masks
