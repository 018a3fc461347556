"""One relay's export: float ONNX, QDQ int8 ONNX, C tables and a parity summary (all as bytes).

The network input is normalized and clipped (docs/relay_agent.md section 3a) before calibration,
quantization and parity; the clip goes into the tables' ``obs_clip``. A normalizer with an input grid
(``step`` > 0) fixes the input QuantizeLinear at scale ``step``, zero point 0, instead of calibrating it.
A quantization-aware network (``net.qat``, trainer/networks.py) fixes every hidden output's
QuantizeLinear at its trained scale (``net.act_scales()``), zero point -128. Its float ONNX model holds
the plain float weights (the "float shadow": ``net.net``, the network with fake quantization off);
"float" in the parity figures is the network's own forward pass, the policy that was trained and that
the float evaluation runs (fake-quantized with QAT), so ``int8_float_action_agreement`` measures int8
against the trained policy; the float ONNX model is checked against the shadow.

`export_policy` returns {"policy_<r>.onnx", "policy_<r>.int8.onnx", "rfw_tables_<r>.h",
"rfw_tables_<r>.c", "summary_<r>.json"}; `build_export_manifest` turns several relays' outputs into
the one manifest.json. Nothing here writes files (the CLI does, with export.common.write_atomic).
"""

from __future__ import annotations

import json
from typing import NamedTuple

import numpy as np

from export.common import N_OBS, ExportError
from export.ctables import RelayRules, generate_tables_c, table_clip, tables_fields
from export.manifest import build_manifest, calibration_summary, default_obs_spec, tool_versions
from export.onnx_export import check_onnx, export_float_onnx, run_onnx
from export.quantize import HIDDEN_ZP, QuantParams, qdq_to_params, quantize_int8
from export.reference import greedy_actions, normalize_obs, reference_q, same_operation


class InputNorm(NamedTuple):
    """The network input's parameters (docs/relay_agent.md section 3a): float32 (26,) ``mean`` and
    ``inv_std``, the ``clip`` (> 0, inf = no clip) and the int8 input grid's ``step`` (0: no grid)."""

    mean: np.ndarray
    inv_std: np.ndarray
    clip: float
    step: float


def normalizer_params(normalizer) -> InputNorm:
    """The ``InputNorm`` of an ObsNormalizer-like object (``.mean``, ``.inv_std``, ``.clip`` and
    ``.step`` if it has them), a dict (``"mean"``, ``"inv_std"``, optional ``"clip"``, ``"step"``) or a
    ``(mean, inv_std[, clip[, step]])`` tuple. Without a clip: inf; without a step: 0."""
    clip, step = np.inf, 0.0
    if isinstance(normalizer, dict):
        mean, inv_std = normalizer["mean"], normalizer["inv_std"]
        clip, step = normalizer.get("clip", np.inf), normalizer.get("step", 0.0)
    elif isinstance(normalizer, tuple | list):
        if len(normalizer) not in (2, 3, 4):
            raise ExportError(f"normalizer tuple must be (mean, inv_std[, clip[, step]]), got {len(normalizer)} items")
        mean, inv_std = normalizer[0], normalizer[1]
        clip = normalizer[2] if len(normalizer) > 2 else clip
        step = normalizer[3] if len(normalizer) > 3 else step
    else:
        mean, inv_std = normalizer.mean, normalizer.inv_std
        clip, step = getattr(normalizer, "clip", np.inf), getattr(normalizer, "step", 0.0)
    conv = [
        np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v, np.float32).reshape(-1)
        for v in (mean, inv_std)
    ]
    for name, v in zip(("mean", "inv_std"), conv, strict=True):
        if v.shape != (N_OBS,) or not np.isfinite(v).all():
            raise ExportError(f"normalizer {name} must be {N_OBS} finite values, got shape {v.shape}")
    clip, step = (v.detach().cpu().numpy() if hasattr(v, "detach") else v for v in (clip, step))
    table_clip(clip)  # > 0, not NaN (ExportError otherwise)
    if isinstance(step, bool | str | bytes) or np.ndim(step) != 0 or not (np.isfinite(step) and step >= 0):
        raise ExportError(f"normalizer step must be a finite number >= 0 (0: no grid), got {step!r}")
    if step > 0 and not np.isfinite(np.float32(clip)):
        raise ExportError("normalizer step > 0 (the int8 input grid) needs a finite clip")
    return InputNorm(conv[0], conv[1], float(np.float32(clip)), float(np.float32(step)))


def normalizer_arrays(normalizer) -> tuple[np.ndarray, np.ndarray]:
    """(mean, inv_std) float32 (26,) (see ``normalizer_params``, which also gives the clip and step)."""
    p = normalizer_params(normalizer)
    return p.mean, p.inv_std


def float_q(net, xn: np.ndarray) -> np.ndarray:
    """Q values of ``net``'s own forward pass (a QAT network: fake-quantized) on normalized observations."""
    import torch

    with torch.no_grad():
        was = net.training
        net.eval()
        try:
            p = next(net.parameters())
            out = net(torch.from_numpy(np.ascontiguousarray(xn)).to(p.dtype)).float().numpy()
        finally:
            net.train(was)
    return out


def float_shadow(net):
    """The plain float Linear/ReLU module of ``net`` (a module with a ``.net`` MLP, e.g. QNetwork, or the
    MLP itself): what the float ONNX export contains; for a QAT network its forward with fake
    quantization off."""
    import torch.nn as nn

    inner = getattr(net, "net", None)
    return inner if isinstance(inner, nn.Module) else net


def _ulp_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| in float32 units in the last place (0: the same bits; +0 and -0 count 0 apart)."""

    def ordered(x):
        i = np.asarray(x, np.float32).view(np.int32).astype(np.int64)
        return np.where(i < 0, -(i & 0x7FFFFFFF), i)

    return np.abs(ordered(a) - ordered(b))


def parity(net, float_onnx: bytes, qdq: bytes, params: QuantParams, xn: np.ndarray,
           counter: np.ndarray) -> dict:
    """Reference vs ORT (QDQ) equality of the float32 Q-values (bit for bit) and int8 vs float action
    agreement on normalized observations. "int8" is the quantized policy (int8 hidden layers, float
    output layer: docs/relay_agent.md section 3b), "float" the float network (torch). ``counter``: the
    observations' raw counter values (observation 25), for the operation agreement."""
    ref_q = reference_q(xn, params)
    ort_q = run_onnx(qdq, xn)
    eq = ref_q.view(np.uint32) == ort_q.view(np.uint32)
    fl_onnx = run_onnx(float_onnx, xn)
    fl_torch = float_q(net, xn)
    fl_shadow = float_q(float_shadow(net), xn)   # == fl_torch without QAT
    a_int8 = greedy_actions(ref_q)
    a_float = greedy_actions(fl_torch)
    top2 = np.sort(ref_q, axis=1)[:, -2:]
    return {
        "n": int(len(xn)),
        "reference_eq_ort_outputs": int(eq.sum()),
        "reference_eq_ort_rows": int(eq.all(axis=1).sum()),
        "outputs": int(eq.size),
        "max_abs_ort_minus_reference": float(np.abs(ort_q - ref_q).max(initial=0.0)),
        # where ORT's kernel differs (if ever): per-action mismatch counts and the size in float32 ULPs
        "mismatch_per_action": [int(v) for v in (~eq).sum(axis=0)],
        "max_mismatch_ulp": int(_ulp_distance(ort_q, ref_q).max(initial=0)),
        # the float ONNX model vs torch's forward of the same plain float weights (the float shadow)
        "float_onnx_max_abs_vs_torch": float(np.abs(fl_onnx - fl_shadow).max(initial=0.0)),
        # int8 vs the float shadow (equal to int8_float_action_agreement without QAT)
        "int8_shadow_action_agreement": float(np.mean(a_int8 == greedy_actions(fl_shadow))),
        "int8_float_action_agreement": float(np.mean(a_int8 == a_float)),
        # the same counter operation (0 and 10 on an idle counter are one operation)
        "int8_float_operation_agreement": float(np.mean(same_operation(a_int8, a_float, counter))),
        "int8_output_ties": int(np.sum(top2[:, 0] == top2[:, 1])),
        "int8_float_max_abs_q": float(np.abs(ref_q - fl_torch).max(initial=0.0)),
    }


def export_policy(
    relay: str,
    net,
    normalizer,
    calibration_obs_raw: np.ndarray,
    k_ch,
    samples_per_cycle: int,
    tick: int,
    provenance: str,
    parity_obs_raw: np.ndarray | None = None,
    *,
    rules: RelayRules,
) -> dict[str, bytes]:
    """All of one relay's artifacts as bytes; ``rules`` the relay's section 4a rules
    (docs/relay_agent.md: supervision, reset interlock, step backstop, decline reset).
    Parity is measured on `parity_obs_raw` (default: the calibration observations). The summary JSON
    carries parity, calibration summary, normalization and quantization figures, for the report and
    the manifest."""
    raw = np.asarray(calibration_obs_raw, dtype=np.float32)
    if raw.ndim != 2 or raw.shape[1] != N_OBS or len(raw) == 0:
        raise ExportError(f"calibration observations must be (n, {N_OBS}), got {raw.shape}")
    mean, inv_std, clip, step = normalizer_params(normalizer)
    xn = normalize_obs(raw, mean, inv_std, clip, step)
    float_onnx = export_float_onnx(net, n_obs=N_OBS)
    check_onnx(float_onnx)
    act_scales = net.act_scales() if getattr(net, "qat", False) else None   # QAT: the trained ranges
    qdq = quantize_int8(float_onnx, xn, in_scale=step if step > 0 else None, act_scales=act_scales)
    check_onnx(qdq)
    params = qdq_to_params(qdq)
    if step > 0 and (params.in_scale != np.float32(step) or params.in_zp != 0):
        raise ExportError(f"QDQ model: input scale {params.in_scale} zero point {params.in_zp}, not the "
                          f"trained input grid (step {step}, zero point 0)")
    check_hidden_scales(params, act_scales)
    versions = tool_versions()
    prov = f"{provenance}; " + ", ".join(f"{k} {v}" for k, v in sorted(versions.items()))
    header, source = generate_tables_c(relay, params, mean, inv_std, k_ch, samples_per_cycle, tick, prov,
                                       obs_clip=clip, rules=rules)
    fields = tables_fields(params, mean, inv_std, k_ch, samples_per_cycle, tick, obs_clip=clip, rules=rules)
    p_raw = raw if parity_obs_raw is None else np.asarray(parity_obs_raw, dtype=np.float32)
    px = xn if parity_obs_raw is None else normalize_obs(p_raw, mean, inv_std, clip, step)
    summary = {
        "relay": relay,
        "provenance": provenance,
        "qat": act_scales is not None,   # quantization-aware network: hidden scales from training
        "parity": parity(net, float_onnx, qdq, params, px, counter=p_raw[:, 25]),
        "calibration": calibration_summary(raw),
        # clip: the tables' obs_clip (FLT_MAX when the normalizer has none), so the JSON stays finite
        "normalization": {
            "mean": [float(v) for v in mean],
            "inv_std": [float(v) for v in inv_std],
            "clip": float(fields["obs_clip"]),
            "step": step,  # the trained input grid (0: none); then in_scale = step, in_zp = 0
        },
        "quantization": {
            "in_scale": float(params.in_scale),
            "in_zp": params.in_zp,
            # per layer; null for the last layer, whose output stays float (doc section 3b)
            "y_scale": [None if lp.float_output else float(lp.y_scale) for lp in params.layers],
            "y_zp": [None if lp.float_output else lp.y_zp for lp in params.layers],
            # QAT: the trained hidden scales the QDQ model was fixed at (null: calibrated); no QAT: null
            "trained_y_scale": None if act_scales is None else
            [None if s is None else float(s) for s in act_scales],
            "tables_checksum": int(fields["checksum"]),
        },
        "k_ch": [float(v) for v in np.asarray(k_ch, np.float64)],
        # the section 4a rules as the tables hold them (float32 values; bs_delay in samples, mc_on 0/1)
        **{k: v if isinstance(v, int) else float(v) for k, v in rules.as_dict().items()},
        "tables_version": int(fields["version"]),
        "samples_per_cycle": int(samples_per_cycle),
        "tick": int(tick),
    }
    return {
        f"policy_{relay}.onnx": float_onnx,
        f"policy_{relay}.int8.onnx": qdq,
        f"rfw_tables_{relay}.h": header.encode("utf-8"),
        f"rfw_tables_{relay}.c": source.encode("utf-8"),
        f"summary_{relay}.json": (json.dumps(summary, indent=2, sort_keys=True) + "\n").encode("utf-8"),
    }


def check_hidden_scales(params: QuantParams, act_scales) -> None:
    """ExportError unless every hidden layer with a trained scale (``act_scales``, None: none) has that
    scale and zero point -128 in the QDQ model."""
    if act_scales is None:
        return
    hidden = [lp for lp in params.layers if not lp.float_output]
    if len(hidden) != len(act_scales):
        raise ExportError(f"QDQ model has {len(hidden)} hidden layers, the network {len(act_scales)} trained scales")
    for i, (lp, s) in enumerate(zip(hidden, act_scales, strict=True), start=1):
        if s is not None and (lp.y_scale != np.float32(s) or lp.y_zp != HIDDEN_ZP):
            raise ExportError(f"QDQ model: hidden layer {i} output scale {lp.y_scale} zero point {lp.y_zp}, "
                              f"not the trained {np.float32(s)} (zero point {HIDDEN_ZP})")


def build_export_manifest(exports: dict[str, dict[str, bytes]], obs_spec: dict | None = None) -> str:
    """manifest.json text for several relays' `export_policy` outputs (hashes of every artifact,
    per-relay normalization and calibration summaries, parity, QAT flags, versions)."""
    artifacts: dict[str, bytes] = {}
    norm, calib, par, qat = {}, {}, {}, {}
    for relay, arts in sorted(exports.items()):
        artifacts.update(arts)
        s = json.loads(arts[f"summary_{relay}.json"])
        norm[relay], calib[relay], par[relay] = s["normalization"], s["calibration"], s["parity"]
        qat[relay] = bool(s.get("qat", False))
    return build_manifest(
        artifacts, obs_spec or default_obs_spec(), norm, calib, tool_versions(), extra={"parity": par, "qat": qat}
    )
