"""numpy integer reference of the quantized policy, reproducing onnxruntime's QGemm bit for bit
(docs/relay_agent.md sections 3a and 3b) when ORT runs with ``export.onnx_export.ort_session_options``
(exact on CPUs without VNNI too).

Input:
        xn  = min(max((obs - mean) * inv_std, -clip), clip)                 (float32)
        x_q = clamp(round_half_even(xn / in_scale) + in_zp, -128, 127)   (float32 division)
Every layer:
    acc = b + (x_q - x_zp) @ w.T                      int32 (exact; bias included)
Hidden layer (int8 output, ReLU fused by y_zp = -128):
    v   = float32(acc) * multiplier[n]                float32 multiply, multiplier = (x_scale*w_scale[n])/y_scale
    v   = clamp(v, -128 - y_zp, 127 - y_zp)           float32 clamp
    y_q = int8(round_half_even(v) + y_zp)
Last layer (float output, the Q-values):
    q   = float32(acc) * multiplier[n]                float32 multiply, multiplier = float32(x_scale*w_scale[n]);
                                                      no clamp, no rounding
Action: the first index of the maximum of q.
"""

from __future__ import annotations

import numpy as np

from export.common import N_ACT
from export.quantize import QuantParams


def normalize_obs(obs: np.ndarray, mean: np.ndarray, inv_std: np.ndarray, clip=np.inf, step=0.0) -> np.ndarray:
    """xn = (obs - mean) * inv_std in float32 (subtract, then multiply), then clipped to [-clip, clip]
    in float32 (clip = inf: no clip), as the firmware does; with ``step`` > 0 then put on the input grid
    ``rint(xn / step) * step`` (float32), the float network's input (trainer.networks.ObsNormalizer).
    The firmware does not grid: its QuantizeLinear at scale ``step``, zero point 0, gives the same codes."""
    obs = np.asarray(obs, dtype=np.float32)
    xn = ((obs - np.asarray(mean, np.float32)) * np.asarray(inv_std, np.float32)).astype(np.float32)
    c = np.float32(clip)
    xn = np.minimum(np.maximum(xn, -c), c).astype(np.float32)
    s = np.float32(step)
    return (np.rint(xn / s) * s).astype(np.float32) if s > 0 else xn


def quantize_input(xn: np.ndarray, params: QuantParams) -> np.ndarray:
    """ONNX QuantizeLinear of the normalized observation to int8."""
    v = np.asarray(xn, dtype=np.float32) / np.float32(params.in_scale)
    v = np.clip(v, np.float32(-128 - params.in_zp), np.float32(127 - params.in_zp))
    return (np.rint(v).astype(np.int32) + params.in_zp).astype(np.int8)


def requantize(acc: np.ndarray, multiplier: np.ndarray, y_zp: int) -> np.ndarray:
    """int32 accumulators -> int8 outputs (float32 multiply, clamp in float, round half even, + zp)."""
    v = acc.astype(np.float32) * np.asarray(multiplier, np.float32)
    v = np.clip(v, np.float32(-128 - y_zp), np.float32(127 - y_zp))
    return (np.rint(v).astype(np.int32) + y_zp).astype(np.int8)


def float_output(acc: np.ndarray, multiplier: np.ndarray) -> np.ndarray:
    """int32 accumulators -> float32 outputs of the last layer: float32(acc) * multiplier[n]."""
    return (acc.astype(np.float32) * np.asarray(multiplier, np.float32)).astype(np.float32)


def layer_accumulators(x_q: np.ndarray, lp) -> np.ndarray:
    """int32 accumulators b + (x_q - x_zp) @ w.T of one layer (OverflowError if outside int32)."""
    acc = (x_q.astype(np.int64) - lp.x_zp) @ lp.w.astype(np.int64).T + lp.b.astype(np.int64)
    if acc.size and (acc.min() < np.iinfo(np.int32).min or acc.max() > np.iinfo(np.int32).max):
        raise OverflowError("int32 accumulator overflow")
    return acc.astype(np.int32)


def layer_forward(x_q: np.ndarray, lp) -> np.ndarray:
    """One layer: int8 outputs of a hidden layer, float32 outputs of the float-output last layer."""
    acc = layer_accumulators(x_q, lp)
    if lp.float_output:
        return float_output(acc, lp.multiplier)
    return requantize(acc, lp.multiplier, lp.y_zp)


def reference_layers(xn: np.ndarray, params: QuantParams) -> list[np.ndarray]:
    """Every layer's output for normalized observations (n, n_obs): the hidden layers' int8 codes,
    then the last layer's float32 Q-values (n, n_act)."""
    x = quantize_input(np.atleast_2d(xn), params)
    outs = []
    for lp in params.layers:
        x = layer_forward(x, lp)
        outs.append(x)
    if not params.layers or not params.layers[-1].float_output:
        raise ValueError("the last layer of the policy must have float output")
    return outs


def reference_q(xn: np.ndarray, params: QuantParams) -> np.ndarray:
    """float32 Q-values (n, n_act) of normalized observations (n, n_obs), bit for bit ORT's."""
    return reference_layers(xn, params)[-1]


def greedy_actions(q: np.ndarray) -> np.ndarray:
    """First index of the maximum per row (the firmware's argmax; Q-values are never NaN)."""
    return np.argmax(q, axis=1)


def same_operation(a: np.ndarray, b: np.ndarray, counter: np.ndarray) -> np.ndarray:
    """(n,) bool: actions ``a`` and ``b`` do the same thing to the counter machine whose observed value
    is ``counter`` (docs/relay_agent.md section 4): equal actions, or countdown (0) and reset (10) on an
    idle counter (counter 0), which both leave it idle and issue no trip."""
    a, b = np.asarray(a), np.asarray(b)
    reset = N_ACT - 1   # the last action (10)
    idle_pair = (np.asarray(counter) == 0) & (np.minimum(a, b) == 0) & (np.maximum(a, b) == reset)
    return (a == b) | idle_pair


def reference_actions(xn: np.ndarray, params: QuantParams) -> np.ndarray:
    """Greedy actions (first maximum on ties, like the firmware's argmax)."""
    return greedy_actions(reference_q(xn, params))
