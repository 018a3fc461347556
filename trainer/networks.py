"""Q network, observation normalizer and safe checkpoints.

- ``QNetwork``: MLP ``Linear(n_obs, 128) - ReLU - Linear(128, 64) - ReLU - Linear(64, n_act)`` on the
  *normalized* observation (the paper's Table IV).
- ``ObsNormalizer``: ``(obs - mean) * inv_std`` in float32, in that order, then a clip to
  ``[-clip, clip]`` (docs/relay_agent.md section 3a, "Network input"; the firmware repeats it).
- ``save_checkpoint`` / ``load_checkpoint``: ``<stem>.pt`` holds only tensors (network state dict and
  the normalizer arrays and clip) and loads with ``torch.load(weights_only=True)``; ``<stem>.json`` holds the
  architecture, the caller's metadata and the sha256 of the ``.pt``, verified on load.

Quantization-aware training (``QNetwork(qat=True)``, ``[dqn] qat``; docs/relay_agent.md section 3b):
the network computes what onnxruntime's QDQ int8 model of it will compute (quant_utils
``compute_scale_zp`` / ``quantize_nparray`` of onnxruntime 1.32, with ``export.quantize.quantize_int8``'s
options), in float32:

- weights, per output channel n, symmetric: ``s_w[n] = float32(2 max|W[n]| / 254)`` (float64 division;
  1 if below float32's smallest normal), ``W_fq = s_w * clamp(rint(W / s_w), -128, 127)``;
- the bias as ORT rounds it to int32 (``quantize_bias_static``): scale ``s_b = float32(s_x * s_w[n])``
  with ``s_x`` the layer's input scale (``layer_in_scales``: the input grid's step ``in_scale`` for the
  first layer, the previous hidden output's ``s`` for the others), ``b_fq = float32(rint(b / s_b)) *
  s_b`` (``fake_quant_bias``; an input scale not known yet: float bias);
- each hidden ReLU output (ReLU fused into the clamp, as ORT's requantization):
  ``y = s * (clamp(rint(h / s) + zp, -128, 127) - zp)``, ``zp = -128``, ``s = float32(a_max / 255)``
  (float64 division), with ``h`` the layer's pre-activation;
- ``a_max`` per hidden layer (buffer ``act_max``, in the state dict and so in the checkpoint): a moving
  average of each observed batch's ReLU output maximum, ``a <- a + 0.01 (max - a)`` in float32, the
  first observation taken as it is (torch's MovingAverageMinMaxObserver). It changes only in a forward
  pass called with ``observe=True`` (the trainer's gradient pass); 0 means not observed yet, and that
  layer runs as a plain ReLU;
- gradients are straight-through: 1 inside the clamp range of the activation codes and 0 outside (so 0
  below ``h = -s / 2``, the fused ReLU, and above the range); the weights' and the bias's gradients
  pass unchanged (a symmetric absmax scale clamps nothing), the scales are constants.

``fake_quant`` is the numpy implementation (the DQN kernel, trainer/kernel/ndq.c, repeats it in C); ``QNetwork.forward``
computes the same float32 operations in torch (``/`` is a division, as ORT's QuantizeLinear, not
torch.fake_quantize's multiply by ``1 / s``). The plain Linear weights (``QNetwork.net``, the "float
shadow") are what the float ONNX export contains; ``export.quantize`` recovers the same int8 weights from
them and takes the activation scales from ``act_scales()``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

CHECKPOINT_FORMAT = "nestrelay-qnet-v1"
QAT_AVERAGING = np.float32(0.01)
"""Averaging constant of the activation ranges' moving average (torch's MovingAverageMinMaxObserver)."""
ACT_ZP, ACT_QMIN, ACT_QMAX = -128, -128, 127
"""int8 hidden activations: the zero point of a [0, a_max] range and the clamp (ORT, asymmetric int8)."""
W_QMIN, W_QMAX = -128, 127
"""int8 weights: ORT's quantize_nparray clamp (the symmetric scale maps max |w| to 127)."""
_F32_TINY = float(np.finfo(np.float32).tiny)
_I32_MIN, _I32_MAX = float(np.iinfo(np.int32).min), float(np.iinfo(np.int32).max)


def act_scale(a_max) -> np.float32:
    """The int8 scale of a ReLU output range [0, a_max]: ``float32(a_max / 255)`` in float64, as ORT's
    compute_scale_zp (rmin 0, qmin -128, qmax 127; its zero point is then -128)."""
    return np.float32(np.float64(np.float32(a_max)) / 255.0)


def weight_scales(w: np.ndarray) -> np.ndarray:
    """Per output channel (row) symmetric int8 scales of ``w`` (out, in), or stacked (..., out, in), as
    ORT's compute_scale_zp with symmetric qmin/qmax -127/127: ``float32((absmax - (-absmax)) / 254)`` in
    float64, 1 where that is below float32's smallest normal number."""
    absmax = np.abs(np.asarray(w, np.float32)).max(axis=-1).astype(np.float64)
    s = (absmax + absmax) / 254.0
    s[s < _F32_TINY] = 1.0
    return s.astype(np.float32)


def fake_quant(v: np.ndarray, s, zp: int, qmin: int, qmax: int, mask: bool = False):
    """``s * (clamp(rint(v / s) + zp, qmin, qmax) - zp)`` in float32 (``rint``: half to even; ``s`` a
    scalar or broadcastable, e.g. (out, 1)), computed as ``s * clamp(rint(v / s), qmin - zp, qmax - zp)``:
    the same numbers, as whole numbers in float32 add and subtract exactly. ``mask``: also return
    ``inside`` (bool, v's shape), the codes inside the clamp range, where the straight-through gradient
    is 1 (0 elsewhere)."""
    code = np.rint(np.asarray(v, np.float32) / s)
    lo, hi = np.float32(qmin - zp), np.float32(qmax - zp)
    inside = (code >= lo) & (code <= hi) if mask else None
    np.clip(code, lo, hi, out=code)
    code *= s
    return (code, inside) if mask else code


def weight_codes(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The int8 codes of ``w`` (out, in), ``clamp(rint(w / s_w), -128, 127)`` (float32, whole numbers),
    and their per-channel scales ``s_w`` (``weight_scales``), as ORT quantizes the weights."""
    s_w = weight_scales(w)
    code = np.rint(np.asarray(w, np.float32) / s_w[..., None]) + np.float32(0.0)   # -0 -> +0
    return np.clip(code, np.float32(W_QMIN), np.float32(W_QMAX)), s_w


def fake_quant_weight(w: np.ndarray) -> np.ndarray:
    """``w`` (out, in) with the int8 per-channel symmetric rounding ORT applies (float32)."""
    code, s_w = weight_codes(w)
    return code * s_w[..., None]


def observe_max(a_max: np.ndarray, i: int, batch_max) -> None:
    """Moving average of hidden layer ``i``'s ReLU output maximum, in place in float32: the first
    observation (``a_max[i] == 0``) is taken as it is, then ``a <- a + 0.01 (max(batch_max, 0) - a)``."""
    m = np.float32(max(np.float32(batch_max), np.float32(0.0)))
    a = np.float32(a_max[i])
    a_max[i] = m if a == 0 else a + QAT_AVERAGING * (m - a)


def layer_in_scales(in_scale, a_max) -> list[np.float32 | None]:
    """The int8 input scale of every layer, for its bias: the network input's (``in_scale``, the input
    grid's step; 0: none) for the first, the previous hidden output's (``act_scale(a_max[i - 1])``;
    a_max 0: none) for the others. None: that layer's input scale is not known, its bias stays float."""
    first = np.float32(in_scale)
    return [first if first > 0 else None] + [act_scale(a) if a > 0 else None for a in np.asarray(a_max)]


def fake_quant_bias(b: np.ndarray, s_x, s_w: np.ndarray) -> np.ndarray:
    """``b`` (out,) as ORT's quantize_bias_static rounds it to int32, dequantized in float32: scale
    ``s_b = float32(s_x) * s_w`` (float32), code ``rint(float64(b) / float64(s_b))`` clipped to int32,
    ``float32(code) * s_b``. ``s_x`` None: ``b`` unchanged (its input scale is not known)."""
    if s_x is None:
        return b
    code, s_b = bias_codes(b, s_x, s_w)
    return (code.astype(np.float32) * s_b).astype(np.float32)


def bias_codes(b: np.ndarray, s_x, s_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ORT's int32 codes of the bias ``b`` (out,) (float64, whole numbers) and their scale ``s_b =
    float32(s_x) * s_w`` (float32), as ``fake_quant_bias`` rounds them."""
    s_b = (np.float32(s_x) * np.asarray(s_w, np.float32)).astype(np.float32)
    code = np.rint(np.asarray(b, np.float64) / s_b.astype(np.float64))
    return np.clip(code, _I32_MIN, _I32_MAX), s_b


def _fake_quant_t(v: torch.Tensor, s: torch.Tensor, zp: int, qmin: int, qmax: int) -> torch.Tensor:
    """torch twin of ``fake_quant`` (the same float32 operations) with the straight-through gradient."""
    code = torch.round(v.detach() / s) + zp
    inside = (code >= qmin) & (code <= qmax)
    y = (code.clamp(qmin, qmax) - zp) * s
    return y + (v - v.detach()) * inside


class QNetwork(nn.Module):
    """``Linear-ReLU-...-Linear`` MLP mapping a normalized observation (B, n_obs) to Q values (B, n_act).

    ``qat``: the quantization-aware network of the module docstring (weights and hidden activations
    fake-quantized, ranges in the buffer ``act_max``); ``self.net`` stays the plain float network (the
    float shadow, ``forward`` with fake quantization off)."""

    def __init__(self, n_obs: int = 26, n_act: int = 11, hidden: Sequence[int] = (128, 64), qat: bool = False):
        super().__init__()
        self.n_obs, self.n_act, self.hidden = int(n_obs), int(n_act), tuple(int(h) for h in hidden)
        self.qat = bool(qat)
        if self.n_obs < 1 or self.n_act < 1 or any(h < 1 for h in self.hidden):
            raise ValueError(f"bad QNetwork shape n_obs={n_obs} n_act={n_act} hidden={hidden}")
        layers: list[nn.Module] = []
        width = self.n_obs
        for h in self.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, self.n_act))
        self.net = nn.Sequential(*layers)
        if self.qat:  # only QAT networks carry them: plain checkpoints keep their state dict
            self.register_buffer("act_max", torch.zeros(len(self.hidden), dtype=torch.float32))
            # the network input's int8 scale (the normalizer's grid step; 0: none), for the first bias
            self.register_buffer("in_scale", torch.zeros((), dtype=torch.float32))

    def forward(self, x: torch.Tensor, observe: bool = False) -> torch.Tensor:
        """Q values; with ``qat`` the fake-quantized network, and ``observe=True`` first updates each
        hidden layer's range with this batch (``observe_max``) before quantizing with it."""
        if not self.qat:
            return self.net(x)
        if not observe and not torch.is_grad_enabled():
            return self._forward_inference(x)
        a_max = self.act_max.numpy()   # a view: observe_max writes the buffer
        linears = list(self.net)[0::2]
        h = x
        for i, lin in enumerate(linears):
            w, b = lin.weight, lin.bias
            s_w = weight_scales(w.detach().numpy())
            # the bias at its int32 rounding (straight through); a_max[i - 1] is this pass's range
            b_fq = fake_quant_bias(b.detach().numpy(), layer_in_scales(self.in_scale, a_max)[i], s_w)
            b = torch.from_numpy(np.array(b_fq, np.float32)) + (b - b.detach())
            h = F.linear(h, _fake_quant_t(w, torch.from_numpy(s_w)[:, None], 0, W_QMIN, W_QMAX), b)
            if i == len(linears) - 1:
                break
            if observe:
                observe_max(a_max, i, h.detach().max().item())
            if a_max[i] > 0:
                h = _fake_quant_t(h, torch.tensor(act_scale(a_max[i])), ACT_ZP, ACT_QMIN, ACT_QMAX)
            else:
                h = torch.relu(h)
        return h

    def _rounded_layers(self) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]]:
        """(weight, bias, output scale or None) per layer as ``forward`` rounds them, cached while the
        parameters and buffers hold the values they were rounded from (compared by value: optimizer
        steps, soft updates and numpy views all write in place)."""
        a_max = self.act_max.numpy()
        key = np.concatenate([t.detach().numpy().ravel() for t in (*self.parameters(), *self.buffers())])
        cached = getattr(self, "_rounded_key", None)
        if cached is None or not np.array_equal(cached, key):
            linears = list(self.net)[0::2]
            in_scales = layer_in_scales(self.in_scale, a_max)
            layers = []
            for i, lin in enumerate(linears):
                w = lin.weight.detach().numpy()
                code, s_w = weight_codes(w)
                b = fake_quant_bias(lin.bias.detach().numpy(), in_scales[i], s_w)
                s_out = act_scale(a_max[i]) if i < len(linears) - 1 and a_max[i] > 0 else None
                layers.append((torch.from_numpy(code * s_w[:, None]),
                               torch.from_numpy(np.array(b, np.float32)),
                               None if s_out is None else torch.tensor(s_out)))
            self._rounded_layers_cache, self._rounded_key = layers, key
        return self._rounded_layers_cache

    def _forward_inference(self, x: torch.Tensor) -> torch.Tensor:
        """``forward`` without gradients on the cached rounded layers (the same float32 operations)."""
        layers = self._rounded_layers()
        h = x
        for i, (w, b, s) in enumerate(layers):
            h = F.linear(h, w, b)
            if i == len(layers) - 1:
                break
            h = torch.relu(h) if s is None else _fake_quant_t(h, s, ACT_ZP, ACT_QMIN, ACT_QMAX)
        return h

    def act_scales(self) -> list[np.float32 | None] | None:
        """The hidden layers' trained int8 output scales ``act_scale(a_max)`` (zero point -128; None for a
        layer not observed yet), or None without QAT."""
        if not self.qat:
            return None
        return [act_scale(a) if a > 0 else None for a in self.act_max.numpy()]


class ObsNormalizer:
    """Per-feature affine normalization and clip (docs/relay_agent.md section 3a), all float32::

        xn = (obs - mean) * inv_std          # subtract, then multiply
        xn = min(max(xn, -clip), clip)
        xn = rint(xn / step) * step           # only with step > 0: the int8 input grid

    ``mean``/``inv_std`` are float32 arrays of length n_obs, ``clip`` a float32 scalar > 0 (``inf``, the
    default, is no clip), ``step`` a float32 scalar >= 0 (0, the default, is no grid; > 0 needs a finite
    clip). With ``step = clip / levels`` (``input_step``) the network is trained on the grid the int8
    firmware's input QuantizeLinear uses (scale ``step``, zero point 0): the float network's input is
    exactly the dequantized int8 input (``rint`` is round half to even, as QuantizeLinear).

    ``fit`` takes the mean and standard deviation over all samples in float64 and rounds them to
    float32; ``inv_std = float32(1 / std)`` where ``std > min_std`` and 1 elsewhere (constant features
    such as absent channels pass through centred). ``fit_normal`` is the trainer's fit:
    normal-operation rows only, floored magnitude spread, status features passed through.
    """

    def __init__(self, mean, inv_std, clip: float = float("inf"), step: float = 0.0):
        self.mean = np.ascontiguousarray(mean, dtype=np.float32)
        self.inv_std = np.ascontiguousarray(inv_std, dtype=np.float32)
        if self.mean.ndim != 1 or self.mean.shape != self.inv_std.shape:
            raise ValueError(f"normalizer mean {self.mean.shape} and inv_std {self.inv_std.shape} "
                             "must be equal 1-d shapes")
        if not (np.all(np.isfinite(self.mean)) and np.all(np.isfinite(self.inv_std))):
            raise ValueError("normalizer mean and inv_std must be finite")
        c = np.asarray(clip)
        if c.shape != () or c.dtype.kind not in "iuf" or not float(c) > 0:
            raise ValueError(f"normalizer clip must be a number > 0 (inf: no clip), got {clip!r}")
        with np.errstate(over="ignore"):  # float64 values above FLT_MAX round to inf (no clip)
            self.clip = np.float32(c)
        st = np.asarray(step)
        if st.shape != () or st.dtype.kind not in "iuf" or not (np.isfinite(st) and float(st) >= 0):
            raise ValueError(f"normalizer step must be a finite number >= 0 (0: no grid), got {step!r}")
        self.step = np.float32(st)
        if self.step > 0 and not np.isfinite(self.clip):
            raise ValueError("normalizer step > 0 (the int8 input grid) needs a finite clip")

    @classmethod
    def identity(cls, n_obs: int) -> ObsNormalizer:
        return cls(np.zeros(n_obs, np.float32), np.ones(n_obs, np.float32))

    @classmethod
    def fit(cls, samples, min_std: float = 1e-6, clip: float = float("inf")) -> ObsNormalizer:
        x = np.asarray(samples, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] < 1:
            raise ValueError(f"normalizer samples must be (n, n_obs) with n >= 1, got {x.shape}")
        mean = x.mean(axis=0)
        std = x.std(axis=0)
        inv = np.where(std > min_std, 1.0 / np.where(std > min_std, std, 1.0), 1.0)
        return cls(mean.astype(np.float32), inv.astype(np.float32), clip)

    @classmethod
    def fit_normal(cls, obs, normal_mask, n_magnitudes: int, std_floor, clip: float,
                   levels: int = 0) -> ObsNormalizer:
        """The network-input normalization of docs/relay_agent.md section 3a.

        ``obs`` (n, n_obs), ``normal_mask`` (n,) bool: the rows of normal operation (before any fault).
        Over those rows, in float64: ``mean`` and ``std`` per feature; for the first ``n_magnitudes``
        features ``std = max(std, std_floor)`` (``std_floor``: one number, or one per magnitude); the
        remaining features (breaker status, counter) get mean 0 and inv_std 1; ``inv_std = 1 / std``
        (1 where ``std`` is 0); both rounded to float32. ``levels`` > 0: the input grid
        ``step = input_step(clip, levels)``; 0: no grid.
        """
        x = np.asarray(obs, dtype=np.float64)
        m = np.asarray(normal_mask)
        if x.ndim != 2:
            raise ValueError(f"normalizer samples must be (n, n_obs), got {x.shape}")
        if m.shape != (x.shape[0],) or m.dtype != np.bool_:
            raise ValueError(f"normal_mask must be ({x.shape[0]},) bool, got {m.shape} {m.dtype}")
        k = int(n_magnitudes)
        if not 0 <= k <= x.shape[1]:
            raise ValueError(f"n_magnitudes {n_magnitudes} outside 0..{x.shape[1]}")
        floor = np.broadcast_to(np.asarray(std_floor, dtype=np.float64), (k,)) if k else np.zeros(0)
        if not (np.all(np.isfinite(floor)) and np.all(floor >= 0)):
            raise ValueError(f"std_floor must be finite numbers >= 0, got {std_floor!r}")
        rows = x[m]
        if rows.shape[0] < 1:
            raise ValueError("normalizer: no normal-operation samples to fit on")
        mean = rows.mean(axis=0)
        std = rows.std(axis=0)
        std[:k] = np.maximum(std[:k], floor)
        mean[k:], std[k:] = 0.0, 1.0
        inv = np.where(std > 0, 1.0 / np.where(std > 0, std, 1.0), 1.0)
        return cls(mean.astype(np.float32), inv.astype(np.float32), clip, input_step(clip, levels))

    @property
    def n_obs(self) -> int:
        return self.mean.shape[0]

    def apply(self, obs) -> np.ndarray:
        """``min(max((obs - mean) * inv_std, -clip), clip)`` in float32 (subtract, multiply, clip), then
        the grid (``step > 0``; class docstring)."""
        x = np.asarray(obs, dtype=np.float32)
        y = (x - self.mean) * self.inv_std
        if np.isfinite(self.clip):  # inf: the clip is the identity (NaN stays NaN either way)
            np.minimum(np.maximum(y, -self.clip, out=y), self.clip, out=y)
        if self.step > 0:
            y = (np.rint(y / self.step) * self.step).astype(np.float32)
        return y

    def invert(self, y) -> np.ndarray:
        """Observation units of a normalized input, ``y / inv_std + mean`` in float32: of ``apply(obs)``,
        the observation as the network's input (clip and grid) shows it."""
        y = np.asarray(y, dtype=np.float32)
        return (y / self.inv_std + self.mean).astype(np.float32)


def input_step(clip: float, levels: int) -> np.float32:
    """The int8 input grid's step ``float32(clip / levels)`` (float64 division), 0 for ``levels = 0``
    (no grid): ``levels = 127`` puts ``±clip`` on the codes ``±127`` (zero point 0)."""
    if isinstance(levels, bool) or not isinstance(levels, int | np.integer) or not 0 <= levels <= 127:
        raise ValueError(f"input levels must be an integer in 0..127 (0: no grid), got {levels!r}")
    return np.float32(float(clip) / int(levels)) if levels else np.float32(0.0)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save_checkpoint(path_stem, net: QNetwork, normalizer: ObsNormalizer, metadata: dict) -> tuple[Path, Path]:
    """Write ``<stem>.pt`` (tensors only) and ``<stem>.json`` (architecture, metadata, sha256)."""
    stem = Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    pt, js = stem.with_name(stem.name + ".pt"), stem.with_name(stem.name + ".json")
    state = {f"net.{k}": v.detach().cpu().clone() for k, v in net.state_dict().items()}
    state["normalizer.mean"] = torch.from_numpy(normalizer.mean.copy())
    state["normalizer.inv_std"] = torch.from_numpy(normalizer.inv_std.copy())
    state["normalizer.clip"] = torch.tensor(float(normalizer.clip), dtype=torch.float32)
    state["normalizer.step"] = torch.tensor(float(normalizer.step), dtype=torch.float32)
    torch.save(state, pt)
    doc = {
        "format": CHECKPOINT_FORMAT,
        "weights_file": pt.name,
        "sha256": _sha256(pt),
        "architecture": {"n_obs": net.n_obs, "n_act": net.n_act, "hidden": list(net.hidden), "qat": net.qat},
        "metadata": metadata,
    }
    js.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return pt, js


def load_checkpoint(path_stem) -> tuple[QNetwork, ObsNormalizer, dict]:
    """Load a checkpoint written by ``save_checkpoint``; ValueError (one line) if anything is off."""
    stem = Path(path_stem)
    pt, js = stem.with_name(stem.name + ".pt"), stem.with_name(stem.name + ".json")
    try:
        doc = json.loads(js.read_text())
        if doc.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"unknown format {doc.get('format')!r}")
        arch = doc["architecture"]
        expected = doc["sha256"]
    except OSError as e:
        raise ValueError(f"checkpoint {js}: unreadable metadata ({e.strerror})") from None
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"checkpoint {js}: unreadable metadata ({e})") from None
    try:
        actual = _sha256(pt)
    except OSError as e:
        raise ValueError(f"checkpoint {pt}: cannot read weights ({e.strerror})") from None
    if actual != expected:
        raise ValueError(f"checkpoint {pt}: sha256 {actual[:12]}... does not match the metadata's "
                         f"{str(expected)[:12]}... (corrupted or replaced weights)")
    try:
        state = torch.load(pt, map_location="cpu", weights_only=True)
        # QAT networks carry their activation ranges ("net.act_max"); checkpoints without: no QAT
        qat = "net.act_max" in state
        if bool(arch.get("qat", False)) != qat:
            raise ValueError(f"architecture qat={arch.get('qat')} but the weights "
                             f"{'carry' if qat else 'lack'} activation ranges")
        net = QNetwork(arch["n_obs"], arch["n_act"], arch["hidden"], qat=qat)
        weights = {k[4:]: v for k, v in state.items() if k.startswith("net.")}
        if qat and "in_scale" not in weights:   # QAT checkpoints before the bias rounding: no input scale
            weights["in_scale"] = torch.zeros((), dtype=torch.float32)
        net.load_state_dict(weights)
        # checkpoints written before the clip existed have no "normalizer.clip": no clip (inf)
        # ... and those written before the input grid no "normalizer.step": no grid (0)
        clip = state["normalizer.clip"].item() if "normalizer.clip" in state else float("inf")
        step = state["normalizer.step"].item() if "normalizer.step" in state else 0.0
        normalizer = ObsNormalizer(state["normalizer.mean"].numpy(), state["normalizer.inv_std"].numpy(),
                                   clip, step)
        if qat and net.in_scale.item() not in (0.0, normalizer.step):
            raise ValueError(f"network input scale {net.in_scale.item()} is not the normalizer's grid step "
                             f"{normalizer.step}")
    except Exception as e:  # noqa: BLE001 - any failure here means a bad file
        msg = str(e).splitlines()[0].split(". ")[0] if str(e) else type(e).__name__   # torch's first sentence
        raise ValueError(f"checkpoint {pt}: cannot load weights ({msg})") from None
    if normalizer.n_obs != net.n_obs:
        raise ValueError(f"checkpoint {pt}: normalizer size {normalizer.n_obs} != n_obs {net.n_obs}")
    net.eval()
    return net, normalizer, doc.get("metadata", {})
