"""Double DQN: network, normalizer, checkpoints, replay buffer, targets and a learning check."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from trainer.buffers import NStepAccumulator, ReplayBatch, ReplayBuffer
from trainer.dqn import DQNAgent, DQNConfig, kernel_threads
from trainer.networks import ObsNormalizer, QNetwork, load_checkpoint, save_checkpoint
from trainer.observation import phase_rotations

ROOT = Path(__file__).resolve().parents[1]


class TorchReference:
    """The gradient step with autograd and ``torch.optim.Adam`` on copies of a one-candidate agent's
    networks (the same double-DQN target, advantage learning, large-margin loss, QAT forward and soft
    update): the reference the agent's compiled step (trainer/kernel/ndq.c) must agree with."""

    def __init__(self, agent: DQNAgent):
        self.cfg = agent.cfg
        self.q, self.q_target = copy.deepcopy(agent.q), copy.deepcopy(agent.q_target)
        self.optimizer = torch.optim.Adam(self.q.parameters(), lr=self.cfg.learning_rate)

    def train_step(self, batch: ReplayBatch, lr: float | None = None) -> float:
        import torch.nn.functional as F

        c = self.cfg
        if lr is not None:
            for group in self.optimizer.param_groups:
                group["lr"] = lr
        q_all = self.q(batch.obs, observe=True)   # first: it updates the QAT ranges
        with torch.no_grad():
            q_next_t = self.q_target(batch.next_obs)
            if c.double_dqn:
                v_next = q_next_t.gather(1, self.q(batch.next_obs).argmax(dim=1, keepdim=True)).squeeze(1)
            else:
                v_next = q_next_t.max(dim=1).values
            y = batch.rewards + c.gamma ** batch.steps * (1.0 - batch.dones) * v_next
            if c.action_gap_alpha:
                q_t = self.q_target(batch.obs)
                gap = q_t.max(dim=1).values - q_t.gather(1, batch.actions.unsqueeze(1)).squeeze(1)
                y = y - c.action_gap_alpha * gap
        loss = F.mse_loss(q_all.gather(1, batch.actions.unsqueeze(1)).squeeze(1), y)
        labelled = batch.teacher_actions >= 0
        if c.teacher_weight and labelled.any():
            q_l, a_e = q_all[labelled], batch.teacher_actions[labelled]
            margin = torch.full_like(q_l, float(c.teacher_margin))
            margin.scatter_(1, a_e.unsqueeze(1), 0.0)
            excess = (q_l + margin).max(dim=1).values - q_l.gather(1, a_e.unsqueeze(1)).squeeze(1)
            loss = loss + c.teacher_weight * excess.sum() / q_all.shape[0]
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(self.q_target.parameters()), list(self.q.parameters()), c.tau)
            if c.qat:
                self.q_target.act_max.copy_(self.q.act_max)
        return loss.item()


# --------------------------------------------------------------------------------------------------
# Network, normalizer, checkpoints
# --------------------------------------------------------------------------------------------------

def test_qnetwork_shape_and_layers():
    net = QNetwork()
    kinds = [type(m).__name__ for m in net.net]
    assert kinds == ["Linear", "ReLU", "Linear", "ReLU", "Linear"]
    assert [(m.in_features, m.out_features) for m in net.net if isinstance(m, torch.nn.Linear)] == [
        (26, 128), (128, 64), (64, 11)]
    out = net(torch.zeros(5, 26))
    assert out.shape == (5, 11) and out.dtype == torch.float32
    with pytest.raises(ValueError):
        QNetwork(26, 11, (0,))


def test_normalizer_fit_and_apply_order():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, (500, 26)).astype(np.float32)
    x[:, 5] = 0.0  # absent channel: constant
    nz = ObsNormalizer.fit(x)
    assert nz.mean.dtype == np.float32 and nz.inv_std.dtype == np.float32
    assert nz.inv_std[5] == 1.0 and nz.mean[5] == 0.0
    y = nz.apply(x)
    assert y.dtype == np.float32
    assert np.array_equal(y, (x - nz.mean) * nz.inv_std)
    assert np.allclose(y[:, :5].mean(0), 0, atol=1e-5) and np.allclose(y[:, :5].std(0), 1, atol=1e-4)


def test_normalizer_clip_apply():
    """docs/relay_agent.md section 3a: subtract, multiply, then clip to [-clip, clip], in float32."""
    rng = np.random.default_rng(1)
    mean, inv = rng.normal(1, 1, 26).astype(np.float32), rng.uniform(0.1, 30, 26).astype(np.float32)
    nz = ObsNormalizer(mean, inv, 24.0)
    assert isinstance(nz.clip, np.float32) and nz.clip == np.float32(24.0)
    x = rng.normal(0, 50, (300, 26)).astype(np.float32)
    x[0] = np.inf
    x[1] = -np.inf
    y = nz.apply(x)
    raw = (x - mean) * inv
    assert y.dtype == np.float32 and y.shape == x.shape
    assert np.array_equal(y, np.minimum(np.maximum(raw, np.float32(-24)), np.float32(24)))
    assert np.array_equal(y, np.clip(raw, np.float32(-24), np.float32(24)))
    assert (np.abs(raw) > 24).mean() > 0.3 and np.all(y[0] == 24) and np.all(y[1] == -24)
    assert np.isnan(nz.apply(np.full(26, np.nan, np.float32))).all()  # NaN passes, as in the C clamp
    assert nz.apply(x[2]).shape == (26,)  # one observation
    # identity: unchanged behaviour (no clip)
    ident = ObsNormalizer.identity(26)
    assert ident.clip == np.inf and np.array_equal(ident.apply(x), x)
    assert ObsNormalizer.fit(x[2:]).clip == np.inf and ObsNormalizer.fit(x[2:], clip=3).clip == 3
    for bad in (0.0, -1.0, float("nan"), True, "24", np.ones(2)):
        with pytest.raises(ValueError, match="clip"):
            ObsNormalizer(mean, inv, bad)


def test_normalizer_fit_normal():
    rng = np.random.default_rng(2)
    n = 4000
    x = np.zeros((n, 26), np.float64)
    x[:, :24] = rng.normal(1.0, 0.2, (n, 24))
    x[:, 3] = 0.0  # absent channel: std 0 -> floored
    x[:, 5] = 1.0 + 0.001 * rng.standard_normal(n)  # tiny spread: floored
    x[:, 24] = rng.integers(0, 2, n)
    x[:, 25] = rng.integers(0, 10, n)
    normal = rng.random(n) < 0.6
    x[~normal, :24] *= 50.0  # fault rows: ignored by the fit
    x = x.astype(np.float32)
    nz = ObsNormalizer.fit_normal(x, normal, 24, 0.05, 24.0)
    rows = x[normal].astype(np.float64)
    mean, std = rows.mean(axis=0), rows.std(axis=0)
    std[:24] = np.maximum(std[:24], 0.05)
    assert nz.mean.dtype == nz.inv_std.dtype == np.float32 and nz.clip == np.float32(24.0)
    assert np.array_equal(nz.mean[:24], mean[:24].astype(np.float32))
    assert np.array_equal(nz.inv_std[:24], (1.0 / std[:24]).astype(np.float32))
    assert nz.inv_std[3] == np.float32(20.0) and nz.inv_std[5] == np.float32(20.0) and nz.mean[3] == 0
    assert np.all(nz.mean[24:] == 0) and np.all(nz.inv_std[24:] == 1)
    assert 4.5 < nz.inv_std[0] < 5.5  # 1 / 0.2: the normal-operation spread, not the fault rows'
    y = nz.apply(x)
    assert np.abs(y).max() == 24 and np.abs(y[normal, :24]).max() < 24
    assert np.array_equal(y[:, 24:], x[:, 24:])  # breaker and counter pass through
    # zero std without a floor: inv_std 1
    z = ObsNormalizer.fit_normal(x, normal, 24, 0.0, np.inf)
    assert z.inv_std[3] == 1.0 and z.clip == np.inf
    with pytest.raises(ValueError, match="normal"):
        ObsNormalizer.fit_normal(x, np.zeros(n, bool), 24, 0.05, 24.0)
    with pytest.raises(ValueError, match="normal_mask"):
        ObsNormalizer.fit_normal(x, normal[:-1], 24, 0.05, 24.0)
    with pytest.raises(ValueError, match="std_floor"):
        ObsNormalizer.fit_normal(x, normal, 24, -1.0, 24.0)
    with pytest.raises(ValueError, match="clip"):
        ObsNormalizer.fit_normal(x, normal, 24, 0.05, 0.0)


def _current_samples(seed: int, n: int = 2000):
    """(rng, obs, normal mask, the current magnitudes' mask (24,), the same over all 26 features):
    ``n`` rows of normal operation with every magnitude near 1 pu, breaker and counter 0."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 26), np.float32)
    x[:, :24] = rng.normal(1.0, 0.1, (n, 24))
    mask = np.tile([True] * 3 + [False] * 3, 4)
    return rng, x, np.ones(n, bool), mask, np.concatenate([mask, [False, False]])   # breaker, counter


def test_checkpoint_round_trip(tmp_path):
    net = QNetwork()
    nz = ObsNormalizer(np.linspace(0, 1, 26), np.linspace(1, 2, 26), 24.0)
    meta = {"relay": "R5", "feeder_hash": "abc", "seed": 3, "config": {"gamma": 0.95}}
    pt, js = save_checkpoint(tmp_path / "ckpt" / "R5", net, nz, meta)
    assert pt.name == "R5.pt" and js.name == "R5.json"
    doc = json.loads(js.read_text())
    assert len(doc["sha256"]) == 64 and doc["metadata"] == meta
    net2, nz2, meta2 = load_checkpoint(tmp_path / "ckpt" / "R5")
    assert meta2 == meta
    assert np.array_equal(nz2.mean, nz.mean) and np.array_equal(nz2.inv_std, nz.inv_std)
    assert isinstance(nz2.clip, np.float32) and nz2.clip == np.float32(24.0)
    x = torch.from_numpy(nz.apply(np.random.default_rng(0).normal(size=(7, 26))))
    with torch.no_grad():
        assert torch.equal(net(x), net2(x))
    assert nz2.step == 0.0
    # the input grid round-trips
    save_checkpoint(tmp_path / "grid" / "R5", net, ObsNormalizer(nz.mean, nz.inv_std, 24.0, 24.0 / 127), {})
    assert load_checkpoint(tmp_path / "grid" / "R5")[1].step == np.float32(24.0 / 127)
    # no clip (inf) round-trips too
    save_checkpoint(tmp_path / "inf" / "R5", net, ObsNormalizer.identity(26), {})
    assert load_checkpoint(tmp_path / "inf" / "R5")[1].clip == np.inf
    assert torch.load(pt, weights_only=True)["normalizer.clip"].dtype == torch.float32


@pytest.fixture
def one_thread():
    """torch on one thread (batch-32 steps gain nothing from two; on a busy machine they lose a lot)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _qat_net(seed: int = 0, a_max=(2.0, 5.0)) -> QNetwork:
    torch.manual_seed(seed)
    net = QNetwork(qat=True)
    net.act_max.copy_(torch.tensor(a_max))
    return net


def test_qat_formulas_are_onnxruntimes():
    """The fake quantizer's scales and codes are those of onnxruntime's quant_utils (the installed
    version): per-channel symmetric int8 weights, and a ReLU output range [0, a_max] (scale, zero point
    -128), quantized by quantize_nparray."""
    from onnx import TensorProto
    from onnxruntime.quantization.quant_utils import compute_data_quant_params, quantize_nparray

    from trainer.networks import act_scale, fake_quant, fake_quant_weight, weight_codes, weight_scales

    rng = np.random.default_rng(0)
    w = (rng.normal(size=(64, 128)) * rng.uniform(1e-3, 2, (64, 1))).astype(np.float32)
    w[3] = 0.0   # an all-zero channel: ORT's scale 1
    s = weight_scales(w)
    for n in range(w.shape[0]):
        zp, s_ort = compute_data_quant_params(w[n], TensorProto.INT8, symmetric=True)
        assert int(zp) == 0 and s_ort.dtype == np.float32 and s[n] == s_ort, n
        codes = quantize_nparray(TensorProto.INT8, w[n], s_ort, zp)
        assert np.array_equal(fake_quant_weight(w)[n], (codes.astype(np.float32) * s_ort).astype(np.float32))
        assert np.array_equal(weight_codes(w)[0][n], codes.astype(np.float32))
    assert s[3] == 1.0
    h = rng.normal(0, 3, (500, 64)).astype(np.float32)
    h[0, :3] = [-0.5 * act_scale(7.3), 255.5 * act_scale(7.3), 1e9]   # half-way points, far above
    for a_max in (np.float32(7.3), np.float32(0.1234567), np.float32(161.9)):
        relu = np.maximum(h, 0) * np.float32(a_max / np.abs(h).max())
        zp, s_ort = compute_data_quant_params(relu.ravel(), TensorProto.INT8, symmetric=False,
                                              rmax_override=a_max)
        assert int(zp) == -128 and act_scale(a_max) == s_ort   # float32(a_max / 255)
        codes = quantize_nparray(TensorProto.INT8, h.ravel(), s_ort, zp).reshape(h.shape)
        y, inside = fake_quant(h, act_scale(a_max), -128, -128, 127, mask=True)
        assert np.array_equal(y, ((codes.astype(np.float32) + 128) * s_ort).astype(np.float32))
        code = np.rint(h / s_ort)
        assert np.array_equal(inside, (code >= 0) & (code <= 255)) and (~inside).any() and inside.any()


def test_qat_straight_through_gradient_is_zero_outside_the_clamp(one_thread):
    """torch (autograd) and numpy (the mask) STE: gradient 1 where the activation code is inside
    -128..127 (rint(h / s) in 0..255), 0 outside; a hidden unit saturated on every row passes no
    gradient to its weights, in the agent's step and in the autograd reference."""
    from trainer.networks import _fake_quant_t, act_scale, fake_quant

    s = act_scale(2.0)
    v = torch.linspace(-3 * float(s), 258 * float(s), 5000, requires_grad=True)
    _fake_quant_t(v, torch.tensor(s), -128, -128, 127).sum().backward()
    code = torch.round(v.detach() / torch.tensor(s))
    want = ((code >= 0) & (code <= 255)).float()
    assert torch.equal(v.grad, want) and (want == 0).sum() > 50 and (want == 1).sum() > 4000
    assert np.array_equal(fake_quant(v.detach().numpy(), s, -128, -128, 127, mask=True)[1], want.numpy() == 1)
    # network level: layer 1 range so small that units 0..9 (bias +50) saturate on every row
    x = torch.from_numpy(np.random.default_rng(0).normal(size=(32, 26)).astype(np.float32))
    for kind in ("numpy", "torch"):
        agent = DQNAgent(DQNConfig(qat=True, learning_rate=1e-3), seed=0)
        with torch.no_grad():
            agent.q.net[0].bias[:10] = 50.0
            agent.q.act_max.copy_(torch.tensor([1.0, 5.0]))
        stepper = agent if kind == "numpy" else TorchReference(agent)
        w0 = stepper.q.net[0].weight.detach().clone()
        rng = np.random.default_rng(1)
        batch = ReplayBatch(x, torch.from_numpy(rng.integers(0, 11, 32)), torch.ones(32), x, torch.zeros(32),
                            torch.ones(32), torch.full((32,), -1, dtype=torch.int64))
        stepper.train_step(batch)
        moved = (stepper.q.net[0].weight.detach() != w0).any(dim=1)
        assert not moved[:10].any() and moved[10:].sum() > 50, kind   # Adam moves only unsaturated rows


def test_qat_forward_paths_agree(one_thread):
    """Every inference path runs the same fake-quantized network: QNetwork.forward, DQNAgent.q_values
    the evaluation's greedy policy; before any range is observed the hidden layers
    are plain ReLUs (weights rounded), and observe=True changes only the online ranges."""
    from trainer.evaluate import greedy_policy
    from trainer.networks import fake_quant_bias, fake_quant_weight, weight_scales

    rng = np.random.default_rng(0)
    norm = ObsNormalizer(np.zeros(26), np.full(26, 0.5), 6.0, 6.0 / 127)
    agent = DQNAgent(DQNConfig(qat=True), seed=2, normalizer=norm)
    assert agent.q.in_scale.item() == norm.step == agent.q_target.in_scale.item()
    obs = rng.normal(0, 4, (400, 26)).astype(np.float32)
    xn = torch.from_numpy(norm.apply(obs))
    # not observed yet: ReLU hidden layers on the rounded weights; only the first layer's input scale
    # (the grid) is known, so only its bias is rounded
    with torch.no_grad():
        lins = agent.q.net[0::2]
        w = [torch.from_numpy(fake_quant_weight(m.weight.numpy())) for m in lins]
        b = [m.bias for m in lins]
        b[0] = torch.from_numpy(fake_quant_bias(b[0].numpy(), norm.step, weight_scales(lins[0].weight.numpy())))
        assert not torch.equal(b[0], lins[0].bias)
        plain = torch.relu(torch.relu(xn @ w[0].T + b[0]) @ w[1].T + b[1]) @ w[2].T + b[2]
        assert torch.allclose(agent.q(xn), plain, atol=1e-5)
        agent.q(xn[:32], observe=True)
    a_max = agent.q.act_max.clone()
    assert (a_max > 0).all() and (agent.q_target.act_max == 0).all()
    with torch.no_grad():
        q_t = agent.q(xn).numpy()
        assert torch.equal(agent.q.act_max, a_max)   # observe=False leaves the ranges
        assert not np.allclose(q_t, agent.q.net(xn).numpy(), atol=1e-3)   # not the float shadow
    np.testing.assert_allclose(agent.q_values(obs), q_t, atol=1e-5)
    assert (agent.greedy(obs) == q_t.argmax(axis=1)).mean() > 0.99
    assert np.array_equal(greedy_policy(agent.q, norm)(obs), q_t.argmax(axis=1))


def test_qat_inference_cache_is_the_training_forward():
    """Without gradients QNetwork rounds its layers once and reuses them: bit-equal to the gradient
    pass, and rounded anew after any in-place write (numpy views too) or a change of range."""
    net = _qat_net(3)
    net.in_scale.fill_(6.0 / 127)
    x = torch.randn(300, 26) * 4

    def same():
        with torch.no_grad():
            cached = net(x)
        return torch.equal(cached, net(x).detach())

    assert same() and same()
    with torch.no_grad():
        before = net(x)
    net.net[0].weight.detach().numpy()[0, :5] *= 1.5     # no version bump: compared by value
    net.act_max.numpy()[1] = 3.0
    assert same()
    with torch.no_grad():
        assert not torch.equal(net(x), before)


def test_qat_ranges_follow_deepcopy_snapshot_and_restore():
    """The agent writes the ranges through views of ``act_max``: a deep copy trains its own,
    and snapshot / restore put them back with the weights."""
    cfg = DQNConfig(learning_starts=0, batch_size=8, buffer_size=64, qat=True)
    agent = DQNAgent(cfg, 4, 11, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(32, 4)).astype(np.float32)
    agent.observe(obs, rng.integers(0, 11, 32), rng.normal(size=32), obs, np.zeros(32, bool))
    agent.update()
    snap, a0 = agent.snapshot(), agent.q.act_max.clone()
    clone = copy.deepcopy(agent)
    for _ in range(5):
        clone.update()
    assert torch.equal(agent.q.act_max, a0) and not torch.equal(clone.q.act_max, a0)
    assert torch.equal(clone.q_target.act_max, clone.q.act_max)
    for _ in range(5):
        agent.update()
    agent.restore(snap)
    assert torch.equal(agent.q.act_max, a0)
    agent.update()
    assert not torch.equal(agent.q.act_max, a0)   # the restored buffer is still the one trained


def test_qat_checkpoint_round_trip(tmp_path):
    """The ranges go into the checkpoint ("net.act_max") and come back; the architecture records qat;
    checkpoints without ranges load as plain networks."""
    net = _qat_net(3, (2.5, 7.25))
    nz = ObsNormalizer(np.zeros(26), np.ones(26), 6.0, 6.0 / 127)
    net.in_scale.fill_(float(nz.step))
    pt, js = save_checkpoint(tmp_path / "R1", net, nz, {})
    assert json.loads(js.read_text())["architecture"]["qat"] is True
    assert torch.load(pt, weights_only=True)["net.act_max"].tolist() == [2.5, 7.25]
    net2, _, _ = load_checkpoint(tmp_path / "R1")
    assert net2.qat and torch.equal(net2.act_max, net.act_max) and net2.act_scales() == net.act_scales()
    assert net2.in_scale.item() == nz.step
    # the first bias's input scale must be the normalizer's grid
    other = ObsNormalizer(np.zeros(26), np.ones(26), 6.0, 6.0 / 100)
    save_checkpoint(tmp_path / "R3", net, other, {})
    with pytest.raises(ValueError, match="grid step"):
        load_checkpoint(tmp_path / "R3")
    x = torch.from_numpy(nz.apply(np.random.default_rng(0).normal(0, 3, (50, 26))))
    with torch.no_grad():
        assert torch.equal(net(x), net2(x))
    plain, _, _ = load_checkpoint(save_checkpoint(tmp_path / "R2", QNetwork(), nz, {})[0].with_suffix(""))
    assert not plain.qat and plain.act_scales() is None and "act_max" not in plain.state_dict()
    # weights and architecture disagreeing about the ranges: refused
    import hashlib

    doc = json.loads(js.read_text())
    doc["architecture"]["qat"] = False
    js.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="activation ranges"):
        load_checkpoint(tmp_path / "R1")
    assert doc["sha256"] == hashlib.sha256(pt.read_bytes()).hexdigest()


def test_checkpoint_without_clip_loads_unclipped(tmp_path):
    """Checkpoints written before the clip existed (no "normalizer.clip" tensor) load with clip = inf."""
    import hashlib

    stem = tmp_path / "old"
    pt, js = save_checkpoint(stem, QNetwork(), ObsNormalizer(np.zeros(26), np.full(26, 2.0), 5.0), {"a": 1})
    state = torch.load(pt, weights_only=True)
    del state["normalizer.clip"], state["normalizer.step"]
    torch.save(state, pt)
    doc = json.loads(js.read_text())
    doc["sha256"] = hashlib.sha256(pt.read_bytes()).hexdigest()
    js.write_text(json.dumps(doc))
    _, nz, meta = load_checkpoint(stem)
    assert nz.clip == np.inf and nz.step == 0 and meta == {"a": 1} and np.all(nz.inv_std == 2.0)


def test_normalizer_input_grid():
    """docs/relay_agent.md section 3a: with step > 0, xn = rint(clip(xn) / step) * step in float32
    (round half to even), the int8 input codes k = -127..127 at step = clip / 127."""
    from trainer.networks import input_step

    step = input_step(24.0, 127)
    assert step == np.float32(24.0 / 127) and input_step(24.0, 0) == 0
    nz = ObsNormalizer(np.zeros(26), np.ones(26), 24.0, step)
    x = np.random.default_rng(1).normal(scale=10, size=(500, 26)).astype(np.float32)
    x[0, :4] = [100.0, -100.0, 0.5 * step, -0.5 * step]  # beyond the clip; exact half-way points
    y = nz.apply(x)
    k = np.rint(np.clip(x, -24, 24) / step)
    assert y.dtype == np.float32 and np.array_equal(y, (k * step).astype(np.float32))
    assert np.array_equal(k[0, :4], [127, -127, 0, 0])  # ties to even
    assert np.abs(y - np.clip(x, -24, 24)).max() <= step / 2 * (1 + 1e-6)
    assert np.array_equal(ObsNormalizer(np.zeros(26), np.ones(26), 24.0).apply(x), np.clip(x, -24, 24))
    for bad in (-0.1, np.nan, np.inf, "a"):
        with pytest.raises(ValueError, match="step"):
            ObsNormalizer(np.zeros(26), np.ones(26), 24.0, bad)
    with pytest.raises(ValueError, match="finite clip"):
        ObsNormalizer(np.zeros(26), np.ones(26), np.inf, 0.1)
    for bad in (-1, 128, 2.5, True):
        with pytest.raises(ValueError, match="levels"):
            input_step(24.0, bad)
    fitted = ObsNormalizer.fit_normal(x, np.ones(500, bool), 24, 0.05, 24.0, levels=127)
    assert fitted.step == step


def test_checkpoint_corruption_refused(tmp_path):
    stem = tmp_path / "R1"
    pt, js = save_checkpoint(stem, QNetwork(), ObsNormalizer.identity(26), {})
    raw = bytearray(pt.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    pt.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="sha256") as e:
        load_checkpoint(stem)
    assert "\n" not in str(e.value)
    # a hash-consistent file that holds a pickled object is refused by weights_only loading
    torch.save({"evil": Path("/")}, pt)
    doc = json.loads(js.read_text())
    import hashlib
    doc["sha256"] = hashlib.sha256(pt.read_bytes()).hexdigest()
    js.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="cannot load") as e:
        load_checkpoint(stem)
    assert "\n" not in str(e.value)
    js.write_text("{not json")
    with pytest.raises(ValueError, match="metadata"):
        load_checkpoint(stem)


# --------------------------------------------------------------------------------------------------
# Replay buffer
# --------------------------------------------------------------------------------------------------

def _rows(k0, k, n_obs=3):
    obs = np.arange(k0, k0 + k, dtype=np.float32)[:, None] * np.ones(n_obs, np.float32)
    return obs, np.arange(k0, k0 + k) % 11, np.arange(k0, k0 + k) * 0.5, obs + 1000, (np.arange(k0, k0 + k) % 2)


def test_buffer_wraparound():
    buf = ReplayBuffer(5, 3)
    buf.add(*_rows(0, 3))
    assert len(buf) == 3 and buf.pos == 3
    buf.add(*_rows(3, 4))  # 3, 4 -> slots 3, 4; 5, 6 -> slots 0, 1
    assert len(buf) == 5 and buf.pos == 2
    assert list(buf.obs[:, 0]) == [5, 6, 2, 3, 4]
    assert list(buf.next_obs[:, 0]) == [1005, 1006, 1002, 1003, 1004]
    assert list(buf.actions) == [5, 6, 2, 3, 4] and list(buf.dones) == [1, 0, 0, 1, 0]
    buf.add(*_rows(100, 12))  # larger than capacity: the newest 5 survive
    assert sorted(buf.obs[:, 0]) == [107, 108, 109, 110, 111] and len(buf) == 5
    # single transition
    buf.add(np.full(3, 7.0), 2, 1.0, np.full(3, 8.0), True)
    assert buf.obs[buf.pos - 1, 0] == 7.0 and buf.dones[buf.pos - 1] == 1.0


def test_nstep_accumulator_by_hand():
    """Two environments, n = 3, gamma 0.5: env 0 runs 4 steps to a truncation, env 1 terminates at
    its third step; every n-step return, next observation, done flag and length by hand."""
    acc = NStepAccumulator(3, 0.5, 2)
    o = lambda e, t: np.array([10 * e + t], np.float32)  # noqa: E731  observation of env e at step t
    r = {0: [1.0, 2.0, 4.0, 8.0], 1: [1.0, 1.0, 16.0]}
    got = []
    for t in range(4):
        env = [0] + ([1] if t < 3 else [])
        done = [False] + ([t == 2] if t < 3 else [])
        out = acc.push(np.array(env), np.stack([o(e, t) for e in env]), np.array([t] * len(env)),
                       np.array([r[e][t] for e in env]), np.stack([o(e, t + 1) for e in env]), np.array(done))
        if out:
            got += list(zip(*out, strict=True))
    assert acc.push(np.array([], int), [], [], [], [], []) == ()
    got += list(zip(*acc.flush([o(0, 4), o(1, 3)]), strict=True))
    rows = sorted((float(x[0][0]), int(x[1]), float(x[2]), float(x[3][0]), bool(x[4]), int(x[5])) for x in got)
    assert rows == [
        (0.0, 0, 1 + 0.5 * 2 + 0.25 * 4, 3.0, False, 3),
        (1.0, 1, 2 + 0.5 * 4 + 0.25 * 8, 4.0, False, 3),
        (2.0, 2, 4 + 0.5 * 8, 4.0, False, 2),          # flushed at the truncation
        (3.0, 3, 8.0, 4.0, False, 1),
        (10.0, 0, 1 + 0.5 * 1 + 0.25 * 16, 13.0, True, 3),   # terminal at env 1's third step
        (11.0, 1, 1 + 0.5 * 16, 13.0, True, 2),
        (12.0, 2, 16.0, 13.0, True, 1),
    ]
    one = NStepAccumulator(1, 0.9, 1).push(np.array([0]), o(0, 0)[None], np.array([4]), np.array([2.5]),
                                           o(0, 1)[None], np.array([False]))
    assert float(one[2][0]) == 2.5 and int(one[5][0]) == 1 and float(one[3][0][0]) == 1.0


def test_buffer_sampling():
    buf = ReplayBuffer(50, 3)
    buf.add(*_rows(0, 20))
    b = buf.sample(np.random.default_rng(0), 64)
    assert isinstance(b, ReplayBatch)
    assert b.obs.shape == (64, 3) and b.next_obs.shape == (64, 3)
    assert b.obs.dtype == torch.float32 and b.actions.dtype == torch.int64
    assert b.rewards.dtype == torch.float32 and b.dones.dtype == torch.float32
    k = b.obs[:, 0].numpy()
    assert np.all((k >= 0) & (k < 20))  # only filled rows
    assert np.array_equal(b.next_obs[:, 0].numpy(), k + 1000)  # rows stay aligned
    assert np.array_equal(b.actions.numpy(), k.astype(int) % 11)
    assert np.array_equal(b.rewards.numpy(), k * 0.5)
    assert len(set(k.tolist())) > 10
    with pytest.raises(ValueError):
        ReplayBuffer(5, 3).sample(np.random.default_rng(0), 1)


def test_decision_share_draws_from_the_arm_and_reset_states():
    """``decision_share``: that share of a minibatch comes from the transitions whose teacher's label is
    not the null action, the rest uniformly; 0 draws exactly what ``rng.integers`` alone draws; a
    decision slot overwritten by a plain transition is never drawn as a decision."""
    buf = ReplayBuffer(100, 3)
    teacher_actions = np.where(np.arange(60) % 20 == 5, 10, np.where(np.arange(60) % 20 == 7, 3, 0))  # 6 decisions
    teacher_actions[:3] = -1                                            # unlabelled rows are no decisions
    buf.add(*_rows(0, 60), teacher_action=teacher_actions)
    assert buf.n_decisions == 6
    dec = set(np.flatnonzero(teacher_actions > 0).tolist())
    idx = buf.indices(np.random.default_rng(1), 4000, 0.25)
    assert set(idx[:1000].tolist()) == dec                      # the first quarter: decisions only
    assert 0.05 < np.isin(idx[1000:], list(dec)).mean() < 0.15  # the rest uniform (6 of 60)
    assert np.array_equal(buf.indices(np.random.default_rng(2), 64),
                          np.random.default_rng(2).integers(0, 60, size=64))
    b = buf.sample(np.random.default_rng(3), 32, 1.0)
    assert set((b.teacher_actions.numpy() > 0).tolist()) == {True}
    small = ReplayBuffer(8, 3)
    small.add(*_rows(0, 4), teacher_action=np.array([0, 10, 0, 0]))    # slot 1 holds a decision
    small.add(*_rows(4, 6))                                     # ...overwritten (slots 4-7, 0, 1)
    idx = small.indices(np.random.default_rng(4), 200, 1.0)
    assert np.all(small.teacher_actions[idx] <= 0) and len(set(idx.tolist())) > 4   # stale: uniform draws
    # the agent's minibatch: the one decision row, 8 times
    agent = DQNAgent(DQNConfig(learning_starts=8, batch_size=8, buffer_size=64, gradient_steps=1,
                               decision_share=1.0, teacher_weight=1.0), 3, 11, seed=0)
    agent.observe(*_rows(0, 16), teacher_action=np.where(np.arange(16) == 3, 10, 0))
    assert agent.update() is not None
    y = agent.last_target[0]
    assert np.all(y == y[0]) and y[0] == pytest.approx(1.5)   # row 3: reward 1.5, terminal


def test_config_matches_paper_and_validates():
    from nestrelay.config import load_config

    d = load_config(ROOT / "configs" / "product.toml").section("dqn")
    cfg = DQNConfig.from_mapping(d)
    # Table IV, plus advantage learning, the large-margin loss, the longer replay buffer, the
    # decision-state share and quantization-aware training as the preset sets them (the defaults,
    # 0, 10,000, 0 and false, are the paper's target, loss, buffer, uniform sampling and float training)
    beyond = {k: d[k] for k in ("action_gap_alpha", "teacher_weight", "teacher_margin", "buffer_size",
                                "decision_share", "qat")}
    assert cfg == DQNConfig(**beyond) and cfg.hidden == (128, 64) and DQNConfig().buffer_size == 10000
    assert DQNConfig().decision_share == 0.0 and cfg.decision_share > 0
    for kw, key in [({"tau": 0.0}, "tau"), ({"gamma": 1.5}, "gamma"), ({"batch_size": 0}, "batch_size"),
                    ({"hidden": [128, -1]}, "hidden"), ({"eps_end": 2.0}, "eps_end"),
                    ({"double_dqn": 1}, "double_dqn"), ({"train_every": 1.5}, "train_every"),
                    ({"learning_rate": float("nan")}, "learning_rate"),
                    ({"action_gap_alpha": 1.0}, "action_gap_alpha"), ({"action_gap_alpha": -0.1}, "action_gap_alpha"),
                    ({"teacher_weight": -1.0}, "teacher_weight"), ({"teacher_margin": float("inf")}, "teacher_margin"),
                    ({"qat": 1}, "qat"), ({"qat": "true"}, "qat"),
                    ({"decision_share": 1.5}, "decision_share"), ({"decision_share": -0.1}, "decision_share")]:
        with pytest.raises(ValueError, match=key):
            DQNConfig(**kw)
    with pytest.raises(ValueError, match="nope"):
        DQNConfig.from_mapping({"nope": 1})


def test_qat_config_key():
    """[dqn] qat: true in the paper preset (its int8 firmware is the trained policy), false in the
    quick one (the paper's float training), a bool, and it makes QAT networks."""
    from nestrelay.config import load_config

    for name, qat in (("product.toml", True), ("paper.toml", False), ("quick.toml", False)):
        d = load_config(ROOT / "configs" / name).section("dqn")
        assert d["qat"] is qat and DQNConfig.from_mapping(d).qat is qat
    assert DQNConfig().qat is False and DQNConfig.from_mapping({"qat": True}).qat is True
    agent = DQNAgent(DQNConfig(qat=True), seed=0)
    assert agent.q.qat and agent.q_target.qat and not DQNAgent(DQNConfig(), seed=0).q.qat
    assert "act_max" not in DQNAgent(DQNConfig(), seed=0).q.state_dict()   # plain state dicts unchanged


def test_epsilon_schedule():
    agent = DQNAgent(DQNConfig(eps_start=1.0, eps_end=0.1, eps_decay_episodes=10), seed=0)
    assert agent.epsilon(0) == 1.0
    assert agent.epsilon(5) == pytest.approx(0.55)
    assert agent.epsilon(10) == pytest.approx(0.1) and agent.epsilon(1000) == pytest.approx(0.1)
    assert DQNAgent(DQNConfig(eps_decay_episodes=0), seed=0).epsilon(0) == 0.02


def test_update_gating_and_act():
    cfg = DQNConfig(learning_starts=40, batch_size=8, train_every=2, buffer_size=100, gradient_steps=1)
    agent = DQNAgent(cfg, 4, 11, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(16, 4)).astype(np.float32)
    agent.observe(obs, rng.integers(0, 11, 16), np.ones(16), obs, np.zeros(16, bool))
    assert agent.update() is None and agent.update() is None  # 16 < learning_starts
    agent.observe(np.tile(obs, (2, 1)), rng.integers(0, 11, 32), np.ones(32), np.tile(obs, (2, 1)),
                  np.zeros(32, bool))
    results = [agent.update() for _ in range(4)]
    assert [r is None for r in results] == [True, False, True, False] and agent.n_updates == 2
    g = agent.greedy(obs)
    assert g.shape == (16,) and np.array_equal(agent.act(obs, 0.0, rng), g)
    a = agent.act(np.tile(obs, (100, 1)), 1.0, np.random.default_rng(1))
    assert a.min() == 0 and a.max() == 10


# --------------------------------------------------------------------------------------------------
# Targets and the gradient step
# --------------------------------------------------------------------------------------------------

def _batch(rng, b=4, n_obs=26):
    return ReplayBatch(
        torch.from_numpy(rng.normal(size=(b, n_obs)).astype(np.float32)),
        torch.from_numpy(rng.integers(0, 11, b)),
        torch.from_numpy(rng.normal(size=b).astype(np.float32)),
        torch.from_numpy(rng.normal(size=(b, n_obs)).astype(np.float32)),
        torch.from_numpy(np.array([0, 1, 0, 0][:b], dtype=np.float32)),
        torch.from_numpy(np.array([1, 1, 3, 2][:b], dtype=np.float32)),
        torch.from_numpy(np.array([-1, 4, -1, 7][:b], dtype=np.int64)),
    )


@pytest.mark.parametrize("double", [True, False])
@pytest.mark.parametrize("alpha", [0.0, 0.6])
def test_td_target_by_hand(double, alpha):
    cfg = DQNConfig(gamma=0.9, tau=0.25, double_dqn=double, action_gap_alpha=alpha)
    agent = DQNAgent(cfg, seed=1)
    with torch.no_grad():  # make the target net differ so double and plain targets disagree
        for p in agent.q_target.parameters():
            p.add_(torch.from_numpy(np.random.default_rng(5).normal(0, 0.3, tuple(p.shape)).astype(np.float32)))
    batch = _batch(np.random.default_rng(2))
    q0, t0 = copy.deepcopy(agent.q), copy.deepcopy(agent.q_target)
    y_hand = []
    with torch.no_grad():
        qo, qt = q0(batch.next_obs).numpy(), t0(batch.next_obs).numpy()
        qt_s = t0(batch.obs).numpy()
    for i in range(4):
        v = qt[i, int(np.argmax(qo[i]))] if double else qt[i].max()
        k = float(batch.steps[i])   # n-step transitions bootstrap with gamma^k
        gap = qt_s[i].max() - qt_s[i, int(batch.actions[i])]   # advantage learning's action gap
        y_hand.append(float(batch.rewards[i]) + (0.9 ** k * v if batch.dones[i] == 0 else 0.0) - alpha * gap)
    assert any(np.argmax(qo[i]) != np.argmax(qt[i]) for i in range(4))
    loss = agent.train_step(batch)
    assert np.allclose(agent.last_target[0], y_hand, rtol=1e-5, atol=1e-5)  # float32 paths
    with torch.no_grad():
        q_sa = q0(batch.obs).numpy()[np.arange(4), batch.actions.numpy()]
    assert loss == pytest.approx(float(np.mean((q_sa - np.array(y_hand)) ** 2)), rel=1e-5)
    # soft update with tau after the gradient step
    with torch.no_grad():
        for pt, p0, p1 in zip(agent.q_target.parameters(), t0.parameters(), agent.q.parameters(), strict=True):
            assert torch.allclose(pt, p0 + 0.25 * (p1 - p0), atol=1e-6)
        changed = any(not torch.equal(a, b) for a, b in zip(agent.q.parameters(), q0.parameters(), strict=True))
    assert changed


def test_large_margin_loss_by_hand():
    lam, margin = 2.5, 3.0
    agent = DQNAgent(DQNConfig(teacher_weight=lam, teacher_margin=margin), seed=1)
    plain = DQNAgent(DQNConfig(), seed=1)
    batch = _batch(np.random.default_rng(2))
    with torch.no_grad():
        q = agent.q(batch.obs).numpy().astype(np.float64)
    excess = 0.0
    for i, a_e in enumerate(batch.teacher_actions.numpy()):
        if a_e >= 0:   # max_a [Q(s, a) + l (a != a_E)] - Q(s, a_E)
            excess += max(q[i, a] + (margin if a != a_e else 0.0) for a in range(11)) - q[i, a_e]
    assert excess > 0
    loss, loss_td = agent.train_step(batch), plain.train_step(batch)
    assert loss == pytest.approx(loss_td + lam * excess / 4, rel=1e-5)
    # labels only where given: with every label -1 the loss is the TD loss
    unlabelled = batch._replace(teacher_actions=torch.full((4,), -1, dtype=torch.int64))
    again = DQNAgent(DQNConfig(teacher_weight=lam, teacher_margin=margin), seed=1)
    assert again.train_step(unlabelled) == pytest.approx(loss_td, rel=1e-6)


def test_large_margin_loss_moves_the_greedy_action_to_the_teachers():
    agent = DQNAgent(DQNConfig(teacher_weight=10.0, teacher_margin=1.0, learning_starts=32, gamma=0.0),
                     seed=0)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(64, 26)).astype(np.float32)
    teacher_action = (obs[:, 0] > 0).astype(np.int64) * 9 + 1   # set 1 or set 10 by the sign of feature 0
    agent.observe(obs, np.zeros(64, np.int64), np.zeros(64), obs, np.ones(64, bool), teacher_action=teacher_action)
    for _ in range(400):
        agent.update()
    assert (agent.greedy(obs) == teacher_action).mean() > 0.95


def test_kernel_step_matches_torch_autograd_and_adam():
    cfg = DQNConfig(learning_rate=1e-3, teacher_weight=0.5, teacher_margin=0.8)
    a_np = DQNAgent(cfg, seed=3)
    a_th = TorchReference(a_np)
    rng = np.random.default_rng(0)
    for _ in range(30):
        b = _batch(rng, 4)
        b = ReplayBatch(*(torch.cat([t] * 8) for t in b))  # batch 32
        l_np, l_th = a_np.train_step(b), a_th.train_step(b)
        assert l_np == pytest.approx(l_th, rel=1e-4, abs=1e-6)
    _assert_same_networks(a_np, a_th)
    x = rng.normal(size=(5, 26)).astype(np.float32)
    with torch.no_grad():
        assert np.allclose(a_np.q_values(x), a_th.q(torch.from_numpy(x)).numpy(), atol=1e-4)
    # the kernel trains the torch module's own parameters
    with torch.no_grad():
        assert np.allclose(a_np.q(torch.from_numpy(x)).numpy(), a_np.q_values(x), atol=1e-6)


def _assert_same_networks(a_np, a_th):
    """The agent's and the autograd reference's online and target networks hold the same parameters."""
    for net_a, net_b in ((a_np.q, a_th.q), (a_np.q_target, a_th.q_target)):
        for p, r in zip(net_a.parameters(), net_b.parameters(), strict=True):
            assert torch.allclose(p, r, atol=2e-5), (p - r).abs().max()


def test_kernel_step_matches_torch_with_qat(one_thread):
    """QAT on: the kernel's step (fake quantization, STE masks) and torch's autograd take the same steps; the
    ranges move identically (moving average of the batch maxima) and the target network copies them."""
    from trainer.networks import fake_quant_weight

    cfg = DQNConfig(learning_rate=1e-3, teacher_weight=0.5, teacher_margin=0.8, action_gap_alpha=0.5, qat=True)
    a_np = DQNAgent(cfg, seed=3)
    a_th = TorchReference(a_np)
    rng = np.random.default_rng(0)
    for k in range(30):
        b = _batch(rng, 4)
        b = ReplayBatch(*(torch.cat([t] * 8) for t in b))  # batch 32
        if k == 0:   # layer 1's ReLU output maximum, with the rounded weights
            w0 = torch.from_numpy(fake_quant_weight(a_th.q.net[0].weight.detach().numpy()))
            first = torch.relu(b.obs @ w0.T + a_th.q.net[0].bias.detach()).max().item()
        l_np, l_th = a_np.train_step(b), a_th.train_step(b)
        assert l_np == pytest.approx(l_th, rel=1e-4, abs=1e-6)
        if k == 0:   # the first observation initialises the average ...
            assert a_np.q.act_max[0].item() == pytest.approx(first, rel=1e-6)
            a0 = a_np.q.act_max.clone()
    assert not torch.equal(a_np.q.act_max, a0)   # ... which then moves
    torch.testing.assert_close(a_np.q.act_max, a_th.q.act_max, rtol=1e-6, atol=0)
    for a in (a_np, a_th):
        assert torch.equal(a.q_target.act_max, a.q.act_max)
    _assert_same_networks(a_np, a_th)
    x = rng.normal(size=(200, 26)).astype(np.float32)
    with torch.no_grad():
        assert np.allclose(a_np.q_values(x), a_th.q(torch.from_numpy(x)).numpy(), atol=1e-4)
    with torch.no_grad():
        assert np.allclose(a_np.q(torch.from_numpy(x)).numpy(), a_np.q_values(x), atol=1e-5)


# --------------------------------------------------------------------------------------------------
# Learning check: a stochastic delayed-reward chain with 11 actions
# --------------------------------------------------------------------------------------------------

CHAIN = np.array([3, 7, 1, 9])  # the one action that advances in each state
TRAP = 10  # ends the episode at once with +0.3 (a myopic learner takes it)
N_OBS, HORIZON = 26, 20


class Chain:
    """Vectorized chain MDP. Each state has one correct action that advances with probability 0.8
    (and ends the episode with reward 1 + U(-0.2, 0.2) from the last state); action 10 ends the
    episode with +0.3; any other action stays with reward -0.1. Truncation at HORIZON steps.
    With gamma 0.95 the optimal policy takes the correct action everywhere."""

    def __init__(self, b, rng):
        self.b, self.rng = b, rng
        self.s = np.zeros(b, dtype=np.int64)
        self.t = np.zeros(b, dtype=np.int64)

    def obs(self):
        o = np.zeros((self.b, N_OBS), dtype=np.float32)
        o[np.arange(self.b), self.s] = 1.0
        o[:, 4] = self.t / HORIZON
        return o

    def step(self, a):
        correct = a == CHAIN[self.s]
        adv = correct & (self.rng.random(self.b) < 0.8)
        last = self.s == len(CHAIN) - 1
        r = np.where(correct, 0.0, -0.1)
        goal = adv & last
        r = np.where(goal, 1.0 + self.rng.uniform(-0.2, 0.2, self.b), r)
        trap = a == TRAP
        r = np.where(trap, 0.3, r)
        term = goal | trap
        self.s = np.where(adv & ~last, self.s + 1, self.s)
        self.t += 1
        trunc = ~term & (self.t >= HORIZON)
        return r.astype(np.float32), term, trunc

    def reset(self, mask):
        self.s[mask] = 0
        self.t[mask] = 0


def test_learns_optimal_policy_on_delayed_reward_chain():
    cfg = DQNConfig(learning_starts=200, eps_decay_episodes=150, eps_end=0.05, learning_rate=1e-3)
    agent = DQNAgent(cfg, N_OBS, 11, seed=0)
    rng = np.random.default_rng(0)
    env = Chain(8, rng)
    episodes = 0
    for _ in range(4000):
        o = env.obs()
        a = agent.act(o, agent.epsilon(episodes // env.b), rng)
        r, term, trunc = env.step(a)
        o2 = env.obs()
        agent.observe(o, a, r, o2, term)
        agent.update()
        end = term | trunc
        episodes += int(end.sum())
        env.reset(end)
    probe = np.zeros((len(CHAIN), N_OBS), dtype=np.float32)
    probe[np.arange(len(CHAIN)), np.arange(len(CHAIN))] = 1.0
    probe[:, 4] = np.arange(len(CHAIN)) / HORIZON
    assert list(agent.greedy(probe)) == list(CHAIN)


def test_no_kernel_is_one_error_line(monkeypatch):
    """The step has one implementation: a kernel that cannot be built is one error line naming it."""
    import trainer.dqn as dqn
    from trainer.build_kernel import NDQ

    def no_compiler(self):
        raise OSError("command 'gcc' failed: No such file or directory\nmore")

    monkeypatch.setattr(dqn, "_NDQ", [])
    monkeypatch.setattr(type(NDQ), "load", no_compiler)
    with pytest.raises(RuntimeError, match=r"trainer/kernel/ndq.c cannot be built.*OSError: command 'gcc'") as e:
        DQNAgent(DQNConfig(), seed=0)
    assert "\n" not in str(e.value)


def test_kernel_refuses_an_action_outside_the_set():
    agent = DQNAgent(DQNConfig(), seed=0)
    batch = _batch(np.random.default_rng(0))
    batch.actions[1] = 11
    before = agent._flat.copy()
    with pytest.raises(ValueError, match="outside 0..n_act-1"):
        agent.train_step(batch)
    assert np.array_equal(agent._flat, before) and agent.n_updates == 0


def test_deepcopy_keeps_parameters_linked():
    cfg = DQNConfig(learning_starts=0, batch_size=8, buffer_size=64)
    agent = DQNAgent(cfg, 4, 11, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(32, 4)).astype(np.float32)
    agent.observe(obs, rng.integers(0, 11, 32), rng.normal(size=32), obs, np.zeros(32, bool))
    agent.update()
    clone = copy.deepcopy(agent)
    assert np.array_equal(clone.q_values(obs), agent.q_values(obs))
    before = agent.q_values(obs)
    for _ in range(5):
        clone.update()
    assert np.array_equal(agent.q_values(obs), before)  # the original is untouched
    with torch.no_grad():  # the clone's torch module follows its numpy training
        assert np.allclose(clone.q(torch.from_numpy(obs)).numpy(), clone.q_values(obs), atol=1e-6)
    assert not np.allclose(clone.q_values(obs), before)


def test_snapshot_restore():
    """A snapshot taken before training puts the online network back exactly (the agent's parameter
    views keep working after the restore)."""
    agent = DQNAgent(DQNConfig(learning_starts=32, batch_size=32), seed=3)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(64, 26)).astype(np.float32)
    q0 = agent.q_values(obs).copy()
    snap = agent.snapshot()
    agent.observe(obs, rng.integers(0, 11, 64), rng.normal(size=64), obs, np.zeros(64, bool))
    for _ in range(20):
        agent.update()
    assert not np.array_equal(agent.q_values(obs), q0)
    agent.restore(snap)
    assert np.array_equal(agent.q_values(obs), q0)
    agent.update()   # training continues from the restored parameters
    assert not np.array_equal(agent.q_values(obs), q0)


def test_nstep_flush_of_some_environments():
    acc = NStepAccumulator(3, 0.5, 2)
    obs = np.zeros((2, 1), np.float32)
    acc.push(np.array([0, 1]), obs, np.array([1, 2]), np.array([1.0, 2.0]), obs + 1, np.array([False, False]))
    out = acc.flush(obs + 5, np.array([1]))
    assert out[1].tolist() == [2] and out[3][0, 0] == 5.0
    assert len(acc.pending[0]) == 1 and len(acc.pending[1]) == 0


def test_phase_rotations_move_every_phase_in_every_history_step():
    perms = phase_rotations(4)
    assert len(perms) == 2
    # feature value = 10 * step + channel (i_a i_b i_c v_a v_b v_c), then breaker 1 and counter 7
    obs = np.r_[(10 * np.arange(4)[:, None] + np.arange(6)[None, :]).reshape(-1), 1, 7].astype(np.float32)
    rot = obs[perms[0]]
    assert rot[:6].tolist() == [1, 2, 0, 4, 5, 3]            # b in a's place, c in b's, a in c's
    assert rot[18:24].tolist() == [31, 32, 30, 34, 35, 33]
    assert rot[24:].tolist() == [1, 7]
    assert obs[perms[0]][perms[0]].tolist() == obs[perms[1]].tolist()   # the two rotations compose


def test_symmetry_augmentation_permutes_raw_values_of_obs_and_next_obs_alike():
    """The buffer stores each transition and its permuted copies (raw values permuted, normalized
    again); a minibatch row is one of them, the same copy for obs and next_obs, every copy drawn."""
    n = 26
    rng = np.random.default_rng(0)
    norm = ObsNormalizer(rng.normal(size=n).astype(np.float32), rng.uniform(0.5, 2, n).astype(np.float32))
    cfg = DQNConfig(batch_size=32, learning_starts=0)
    agent = DQNAgent(cfg, n, 11, seed=0, normalizer=norm, symmetries=phase_rotations(4))
    raw = rng.normal(size=(600, n)).astype(np.float32)
    agent.observe(raw, np.zeros(600, np.int64), np.zeros(600), raw + 1, np.zeros(600, bool))
    perms = [np.arange(n)] + phase_rotations(4)
    buf = agent.buffer
    assert buf.views == 3 and np.array_equal(buf.obs[:600], norm.apply(raw))
    for k, p in enumerate(perms):
        np.testing.assert_allclose(buf.obs_views[k, :600], norm.apply(raw[:, p]), atol=1e-5)
        np.testing.assert_allclose(buf.next_obs_views[k, :600], norm.apply((raw + 1)[:, p]), atol=1e-5)
    x, _ = agent._sample(np.array([20]))
    obs, nxt = x[:, 0, :32].reshape(-1, n), x[:, 0, 32:].reshape(-1, n)
    seen = set()
    for o, o_next in zip(obs, nxt, strict=True):
        (k, i), = np.argwhere((buf.obs_views[:, :600] == o).all(axis=2))[:1]
        assert np.array_equal(o_next, buf.next_obs_views[k, i])
        seen.add(int(k))
    assert seen == {0, 1, 2}
    with pytest.raises(ValueError, match="permutations"):
        DQNAgent(DQNConfig(), n, 11, symmetries=[np.zeros(n, np.int64)])
    with pytest.raises(ValueError, match=r"obs must be \(3, k, 26\)"):
        buf.add(raw[:2], 0, 0.0, raw[:2], False)


@pytest.mark.parametrize("threads", [1, 2])
def test_stacked_candidates_train_as_they_would_alone(one_thread, threads):
    """Two candidates stacked in one agent, given the same transitions and each its own count of update
    calls (a candidate with fewer steps due sits the other's extra steps out), end bit-identical to two
    one-candidate agents with their seeds, with the stacked steps on one kernel thread or two: weights,
    ranges, Adam state, step counts, Q values, and the split-off ``candidate(c)``; the product preset's
    step (QAT, large margin, advantage learning, decision share, phase rotations)."""
    from nestrelay.config import load_config

    d = load_config(ROOT / "configs" / "product.toml").section("dqn")
    cfg = DQNConfig.from_mapping({**d, "learning_starts": 64, "buffer_size": 2000})
    norm = ObsNormalizer(np.zeros(26), np.full(26, 0.5), 6.0, 6.0 / 127)
    rng = np.random.default_rng(0)
    obs = rng.normal(0, 4, (600, 26)).astype(np.float32)
    teacher_action = np.where(rng.random(600) < 0.5, rng.integers(0, 11, 600), -1)
    act, rew, done = rng.integers(0, 11, 600), rng.normal(size=600), rng.random(600) < 0.05
    kw = {"normalizer": norm, "symmetries": phase_rotations(4)}
    stacked = DQNAgent(cfg, seed=[5, 9], **kw)
    alone = [DQNAgent(cfg, seed=s, **kw) for s in (5, 9)]
    for c, a in enumerate(alone):
        for agent, cand in ((a, 0), (stacked, c)):
            agent.observe(obs[:300], act[:300], rew[:300], obs[1:301], done[:300],
                          teacher_action=teacher_action[:300], candidate=cand)
    for calls in [(3, 5), (0, 2), (4, 4), (1, 0)] * 4:
        with kernel_threads(threads):
            losses = stacked.update(np.array(calls))
        for a, n in zip(alone, calls, strict=True):
            a.update(n)   # the same calls in one (the draws of a call's steps are drawn together)
        assert np.isnan(losses[np.array(calls) == 0]).all()
    x = rng.normal(0, 4, (2, 50, 26)).astype(np.float32)
    q = stacked.q_values(x)
    assert q.shape == (2, 50, 11) and stacked.act(x, 0.5, rng).shape == (2, 50)
    for c, a in enumerate(alone):
        one = stacked.candidate(c)
        assert one.n_updates == a.n_updates == int(stacked.updates[c]) and one.n_updates > 0
        for mine, theirs in ((one._flat, a._flat), (one._flat_t, a._flat_t), (one._amax, a._amax), (one._m, a._m)):
            assert np.array_equal(mine, theirs)
        assert np.array_equal(q[c], a.q_values(x[c])) and np.array_equal(one.q_values(x[c]), q[c])
        with torch.no_grad():   # the split-off agent's torch module is its own trained network
            np.testing.assert_allclose(one.q(torch.from_numpy(norm.apply(x[c]))).numpy(), q[c], atol=1e-5)
    assert not np.array_equal(q[0], q[1])
    with pytest.raises(ValueError, match="one-candidate"):
        stacked.snapshot(0) and stacked.q.state_dict()
    with pytest.raises(ValueError, match="candidates"):
        stacked.q_values(x[0])
