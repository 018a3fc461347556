"""export/: float ONNX, int8 QDQ quantization (float output layer), integer reference == onnxruntime,
C tables, manifest."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
import torch.nn as nn

from export.common import ExportError, linear_layers, write_atomic
from export.ctables import (
    FLT_MAX,
    TABLE_LAYOUT,
    TABLES_VERSION,
    RelayRules,
    generate_tables_c,
    table_clip,
    tables_checksum,
    tables_fields,
)
from export.manifest import build_manifest, calibration_summary, default_obs_spec, verify_artifact
from export.onnx_export import check_onnx, export_float_onnx, run_onnx
from export.pipeline import build_export_manifest, export_policy, float_q, normalizer_arrays, normalizer_params
from export.quantize import ort_multiplier, qdq_to_params, quantize_int8, strip_output_qdq
from export.reference import (
    layer_accumulators,
    normalize_obs,
    quantize_input,
    reference_layers,
    reference_q,
    same_operation,
)

ROOT = Path(__file__).resolve().parents[1]
INCLUDE = ROOT / "firmware" / "include"
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-ffp-contract=off"]
N_PARITY = 12_000


def make_net(seed: int = 0) -> nn.Sequential:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(26, 128), nn.ReLU(), nn.Linear(128, 64), nn.ReLU(), nn.Linear(64, 11))


class WrappedQNet(nn.Module):
    """Stand-in for trainer.networks.QNetwork: the MLP as `.net`."""

    def __init__(self, seq: nn.Sequential):
        super().__init__()
        self.net = seq

    def forward(self, x):
        return self.net(x)


def synth_obs(n: int, seed: int = 0) -> np.ndarray:
    """Relay-like raw observations: 4 history steps x (i_a, i_b, i_c, v_a, v_b, v_c) in per unit,
    breaker 0/1, counter 0..9. Scenario mix: normal load, faults of 1-3 phases starting within the
    history window, cleared faults (breaker open), single-phase lines (absent channels)."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((n, 26), np.float32)
    load = rng.uniform(0.2, 1.1, (n, 1))
    cur = load * (1 + 0.03 * rng.standard_normal((n, 3)))
    volt = 1.0 + 0.02 * rng.standard_normal((n, 3))
    kind = rng.choice(4, size=n, p=[0.35, 0.45, 0.12, 0.08])  # normal, fault, cleared, 1-phase line
    faulted = rng.random((n, 3)) < rng.choice([0.34, 0.67, 1.0], size=(n, 1))
    i_fault = rng.uniform(1.5, 15.0, (n, 1)) * (1 + 0.1 * rng.standard_normal((n, 3)))
    v_sag = rng.uniform(0.02, 0.85, (n, 1)) * (1 + 0.05 * rng.standard_normal((n, 3)))
    start = rng.integers(0, 4, n)  # history step at which the fault appears
    breaker = np.ones(n, np.float32)
    for k in range(4):
        i_k, v_k = cur.copy(), volt.copy()
        f = (kind == 1)[:, None] & faulted & (k >= start)[:, None]
        ramp = np.where((k == start)[:, None], rng.uniform(0.3, 1.0, (n, 1)), 1.0)  # DFT window ramp
        i_k = np.where(f, cur + ramp * (i_fault - cur), i_k)
        v_k = np.where(f, volt + ramp * (v_sag - volt), v_k)
        cl = (kind == 2)[:, None] & (k >= start)[:, None]
        i_k = np.where(cl, 0.01 * rng.random((n, 3)), i_k)
        v_k = np.where(cl, rng.choice([0.0, 1.0], size=(n, 1)) * volt, v_k)
        obs[:, 6 * k : 6 * k + 3] = i_k
        obs[:, 6 * k + 3 : 6 * k + 6] = v_k
    one_phase = kind == 3
    obs[np.ix_(one_phase, [c for k in range(4) for c in (6 * k + 1, 6 * k + 2, 6 * k + 4, 6 * k + 5)])] = 0.0
    breaker[kind == 2] = 0.0
    obs[:, 24] = breaker
    counter = np.where(rng.random(n) < 0.6, 0, rng.integers(1, 10, n))
    obs[:, 25] = counter
    return np.abs(obs).astype(np.float32)


def make_normalizer(raw: np.ndarray):
    mean = raw.mean(axis=0).astype(np.float32)
    std = raw.std(axis=0).astype(np.float32)
    return mean, (1.0 / np.maximum(std, np.float32(1e-3))).astype(np.float32)


K_CH = np.array([1.1e-9, 1.2e-9, 1.3e-9, 2.5e-10, 2.5e-10, 0.0], np.float64)
CLIP = np.float32(6.0)  # synth_obs fault currents reach ~15 pu: many normalized features beyond 6
SUP = np.float32(1.3)  # an overcurrent supervision level (pu), docs/relay_agent.md section 4a
SUPERVISION = {"sup_pu": SUP, "il_pu": np.float32(1.7), "il_rel": 0.9,   # and the reset interlock's level, ratio,
               "il_rise": 1.3, "il_k": np.float32(1 / 64),                  # rise, reference step,
               "il_v_hold": 0.9, "il_v_rise": 0.02,                         # voltage hold and its recovery,
               "bs_pu": np.float32(0.4), "bs_rise": 1.3, "bs_drop": 1.15,   # the step backstop's level, rises,
               "bs_k": np.float32(1 / 64), "bs_delay": 192,                 # reference step and delay (samples),
               "dr_rel": 0.85, "mc_on": 1}                                  # the decline reset's ratio,
                                                                            # the monotone countdown on
RULES = RelayRules(**SUPERVISION)


@pytest.fixture(scope="module")
def setup():
    net = make_net(0)
    raw = synth_obs(N_PARITY, seed=1)
    mean, inv_std = make_normalizer(raw[:4000])
    xn = normalize_obs(raw, mean, inv_std, CLIP)
    float_onnx = export_float_onnx(net)
    calib = xn[:6000]  # calibrate on half: the other half also exercises saturation
    qdq = quantize_int8(float_onnx, calib)
    params = qdq_to_params(qdq)
    return dict(
        net=net, raw=raw, mean=mean, inv_std=inv_std, clip=CLIP, xn=xn, float_onnx=float_onnx, qdq=qdq,
        params=params,
    )


# --------------------------------------------------------------------------------------------- ONNX


def test_float_onnx_is_gemm_opset17_and_matches_torch(setup):
    model = check_onnx(setup["float_onnx"])
    assert model.opset_import[0].version == 17
    assert [n.op_type for n in model.graph.node] == ["Gemm", "Relu", "Gemm", "Relu", "Gemm"]
    inp, out = model.graph.input[0], model.graph.output[0]
    assert inp.name == "obs" and out.name == "q"
    assert inp.type.tensor_type.shape.dim[0].dim_param and inp.type.tensor_type.shape.dim[1].dim_value == 26
    assert out.type.tensor_type.shape.dim[1].dim_value == 11
    xn = setup["xn"]
    ref = float_q(setup["net"], xn)
    # float32 sums in another order (ORT's sgemm kernels vary with the CPU): equal to ~1e-6 relative
    np.testing.assert_allclose(run_onnx(setup["float_onnx"], xn), ref, rtol=1e-5, atol=1e-5)
    assert run_onnx(setup["float_onnx"], xn[:1]).shape == (1, 11)  # dynamic batch
    assert export_float_onnx(setup["net"]) == setup["float_onnx"]  # deterministic bytes


def test_layer_extraction_accepts_wrapper_and_refuses_other_shapes(setup):
    seq = setup["net"]
    assert export_float_onnx(WrappedQNet(seq)) == setup["float_onnx"]
    assert [w.shape for w, _ in linear_layers(WrappedQNet(seq))] == [(128, 26), (64, 128), (11, 64)]
    with pytest.raises(ExportError):
        linear_layers(nn.Sequential(nn.Linear(26, 8), nn.Tanh(), nn.Linear(8, 11)))
    with pytest.raises(ExportError):
        linear_layers(nn.Sequential(nn.Linear(26, 8), nn.ReLU()))
    with pytest.raises(ExportError):
        export_float_onnx(make_net(), n_obs=25)


def test_corrupt_or_invalid_onnx_is_one_clear_error(setup, tmp_path):
    good = setup["float_onnx"]
    cases = [good[: len(good) // 2], b"\x00garbage" * 10, tmp_path / "missing.onnx"]
    broken = onnx.load_model_from_string(good)
    broken.graph.node[0].op_type = "NoSuchOp"
    cases.append(broken.SerializeToString())
    renamed = onnx.load_model_from_string(good)
    renamed.graph.output[0].name = "other"
    cases.append(renamed.SerializeToString())
    (tmp_path / "trunc.onnx").write_bytes(good[:1000])
    cases.append(tmp_path / "trunc.onnx")
    for c in cases:
        with pytest.raises(ExportError) as ei:
            check_onnx(c)
        msg = str(ei.value)
        assert msg and "\n" not in msg


# --------------------------------------------------------------------------------------------- QDQ


def test_qdq_graph_structure_and_ort_fuses_qgemm(setup, tmp_path):
    model = onnx.load_model_from_string(setup["qdq"])
    ops = [n.op_type for n in model.graph.node]
    assert "Relu" not in ops and ops.count("Gemm") == 3
    last = next(n for n in model.graph.node if n.op_type == "Gemm" and n.name == "fc3")
    assert last.output[0] == "q"  # the last Gemm writes the float output: no output Q/DQ
    assert ops.count("QuantizeLinear") == 3  # the input and the two hidden outputs
    p = setup["params"]
    assert [lp.y_zp for lp in p.layers[:2]] == [-128, -128]
    assert [lp.float_output for lp in p.layers] == [False, False, True]
    assert p.layers[2].y_scale is None and p.layers[2].y_zp is None
    for lp, (w, _) in zip(p.layers, linear_layers(setup["net"]), strict=True):
        assert lp.w.dtype == np.int8 and lp.w.shape == w.shape and lp.b.dtype == np.int32
        assert lp.w_scale.shape == (w.shape[0],) and np.all(lp.w_scale > 0)
        # symmetric per channel: max |w| of each row maps to 127
        assert np.all(np.abs(lp.w.astype(np.int32)).max(axis=1) == 127)
        np.testing.assert_allclose(
            lp.w.astype(np.float32) * lp.w_scale[:, None], w, atol=float(lp.w_scale.max())
        )
    assert p.layers[1].x_scale == p.layers[0].y_scale and p.layers[2].x_zp == -128
    # what ORT runs: QuantizeLinear, 3 x QGemm (the last with float output), no DequantizeLinear
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.optimized_model_filepath = str(tmp_path / "opt.onnx")
    so.log_severity_level = 3
    ort.InferenceSession(setup["qdq"], so, providers=["CPUExecutionProvider"])
    opt_ops = [n.op_type for n in onnx.load(str(tmp_path / "opt.onnx")).graph.node]
    assert opt_ops == ["QuantizeLinear", "QGemm", "QGemm", "QGemm"]


def test_multiplier_is_float32_xscale_times_wscale_over_yscale(setup):
    hidden, last = setup["params"].layers[:-1], setup["params"].layers[-1]
    for lp in hidden:
        want = np.array(
            [np.float32(np.float32(lp.x_scale) * np.float32(s)) / np.float32(lp.y_scale) for s in lp.w_scale],
            np.float32,
        )
        assert lp.multiplier.dtype == np.float32
        assert np.array_equal(lp.multiplier.view(np.uint32), want.view(np.uint32))
        assert np.array_equal(ort_multiplier(lp.x_scale, lp.w_scale, lp.y_scale), want)
    # the float-output layer: the output scale x_scale * w_scale[n], one float32 product
    want = np.array([np.float32(last.x_scale) * np.float32(s) for s in last.w_scale], np.float32)
    assert last.multiplier.dtype == np.float32
    assert np.array_equal(last.multiplier.view(np.uint32), want.view(np.uint32))
    assert np.array_equal(ort_multiplier(last.x_scale, last.w_scale).view(np.uint32), want.view(np.uint32))


def test_reference_equals_onnxruntime_bit_for_bit(setup):
    xn, p, qdq = setup["xn"], setup["params"], setup["qdq"]
    assert len(xn) >= 10_000
    ref_q = reference_q(xn, p)
    ort_q = run_onnx(qdq, xn)
    assert ref_q.dtype == ort_q.dtype == np.float32
    eq = ref_q.view(np.uint32) == ort_q.view(np.uint32)
    bad = np.argwhere(~eq)
    assert eq.all(), f"{len(bad)} of {eq.size} outputs differ, first at {bad[:5].tolist()}"
    # the float output rule itself: q[n] = float32(acc[n]) * float32(x_scale * w_scale[n])
    h = reference_layers(xn, p)
    last = p.layers[-1]
    acc = layer_accumulators(h[-2], last)
    rule = acc.astype(np.float32) * (np.float32(last.x_scale) * last.w_scale.astype(np.float32))
    assert np.array_equal(rule.view(np.uint32), ort_q.view(np.uint32))
    assert len(np.unique(ort_q)) > 1000  # Q-values, not a few hundred int8 levels
    # one observation at a time (ORT's M = 1 path) too
    one = np.concatenate([run_onnx(qdq, xn[i : i + 1]) for i in range(0, 400, 4)])
    assert np.array_equal(one.view(np.uint32), ref_q[0:400:4].view(np.uint32))
    # the saturating half (not in the calibration set) hits the hidden layers' clamps
    assert any((y == 127).any() for y in h[:-1])


def test_reference_saturates_out_of_range_inputs(setup):
    xn, p = setup["xn"], setup["params"]
    extreme = np.concatenate([xn[:200] * 50.0, -xn[:200] * 50.0, np.zeros((1, 26), np.float32)]).astype(
        np.float32
    )
    ref_q = reference_q(extreme, p)
    assert np.array_equal(ref_q.view(np.uint32), run_onnx(setup["qdq"], extreme).view(np.uint32))


def test_qdq_structure_is_checked(setup):
    """qdq_to_params accepts exactly the stripped structure: plain quantize_static output (the last
    Gemm's output still Q/DQ'd) and other shapes are one clear ExportError."""
    model = onnx.load_model_from_string(setup["qdq"])
    # put an output Q/DQ back after the last Gemm (what quantize_static writes)
    from onnx import helper, numpy_helper

    g = model.graph
    last = next(n for n in g.node if n.op_type == "Gemm" and n.output[0] == "q")
    last.output[0] = "fc3_out"
    g.initializer.extend([numpy_helper.from_array(np.array(0.5, np.float32), "q_scale"),
                          numpy_helper.from_array(np.array(3, np.int8), "q_zp")])
    g.node.extend([helper.make_node("QuantizeLinear", ["fc3_out", "q_scale", "q_zp"], ["fc3_q"]),
                   helper.make_node("DequantizeLinear", ["fc3_q", "q_scale", "q_zp"], ["q"])])
    quantized_out = model.SerializeToString()
    with pytest.raises(ExportError, match="last Gemm .* is quantized") as ei:
        qdq_to_params(quantized_out)
    assert "\n" not in str(ei.value)
    # stripping it gives back the policy model, bit for bit the same parameters and outputs
    stripped = strip_output_qdq(quantized_out)
    p = qdq_to_params(stripped)
    for a, b in zip(p.layers, setup["params"].layers, strict=True):
        assert np.array_equal(a.multiplier, b.multiplier) and np.array_equal(a.w, b.w)
    xn = setup["xn"][:500]
    assert np.array_equal(run_onnx(stripped, xn).view(np.uint32), run_onnx(setup["qdq"], xn).view(np.uint32))
    assert "q_scale" not in {t.name for t in onnx.load_model_from_string(stripped).graph.initializer}
    with pytest.raises(ExportError, match="nothing to strip"):
        strip_output_qdq(setup["qdq"])  # already stripped
    # the graph output feeding another node, a second output
    m2 = onnx.load_model_from_string(setup["qdq"])
    m2.graph.node.append(helper.make_node("QuantizeLinear", ["q", "fc3.bias_quantized_scale"], ["q8"]))
    m2.graph.output.append(onnx.helper.make_tensor_value_info("q8", onnx.TensorProto.INT8, ["N", 11]))
    with pytest.raises(ExportError, match="graph output"):
        qdq_to_params(m2.SerializeToString())
    # a hidden layer writing the graph output (a missing layer of quantization)
    m3 = onnx.load_model_from_string(setup["qdq"])
    m3.graph.node[-1].op_type = "Relu"
    with pytest.raises(ExportError):
        qdq_to_params(m3.SerializeToString())


def test_int8_and_float_actions_agree(setup):
    xn, p = setup["xn"], setup["params"]
    q = reference_q(xn, p)
    agree = float(np.mean(np.argmax(q, axis=1) == np.argmax(float_q(setup["net"], xn), axis=1)))
    print(f"int8/float argmax agreement (random-init net, synthetic obs): {agree:.4f}")
    assert agree >= 0.95


# --------------------------------------------------------------------------------------------- C tables


def _header_struct_fields() -> list[str]:
    text = (INCLUDE / "rfw_tables.h").read_text()
    body = re.search(r"typedef struct \{(.*?)\} rfw_tables_t;", text, re.S).group(1)
    body = re.sub(r"/\*.*?\*/", "", body, flags=re.S)
    names = []
    for decl in body.split(";"):
        decl = decl.strip()
        if decl:
            for part in decl.split(None, 1)[1].split(","):
                names.append(part.strip().split("[")[0])
    return names


def test_layout_matches_firmware_header():
    assert [n for n, _, _ in TABLE_LAYOUT] == _header_struct_fields()
    text = (INCLUDE / "rfw_tables.h").read_text()
    assert re.search(r"#define RFW_TABLES_VERSION (\d+)u", text).group(1) == str(TABLES_VERSION)


def _fields(setup, spc=16, tick=1):
    return tables_fields(setup["params"], setup["mean"], setup["inv_std"], K_CH, spc, tick, obs_clip=CLIP,
                         rules=RULES)


def test_checksum_covers_every_field(setup):
    f = _fields(setup)
    crc = tables_checksum(f)
    assert crc == int(f["checksum"])
    for name, _, _ in TABLE_LAYOUT:
        if name == "checksum":
            continue
        g = dict(f)
        a = f[name].copy()
        a.reshape(-1).view(np.uint8)[0] ^= 1
        g[name] = a
        assert tables_checksum(g) != crc, name
    with pytest.raises(ExportError):
        tables_fields(setup["params"], setup["mean"], setup["inv_std"], K_CH, 65, 1, obs_clip=CLIP, rules=RULES)
    with pytest.raises(ExportError):
        tables_fields(setup["params"], setup["mean"][:25], setup["inv_std"], K_CH, 16, 1, obs_clip=CLIP, rules=RULES)
    with pytest.raises(TypeError):  # the clip is required: a table set never silently loses it
        tables_fields(setup["params"], setup["mean"], setup["inv_std"], K_CH, 16, 1, rules=RULES)
    with pytest.raises(ExportError, match="RelayRules"):
        tables_fields(setup["params"], setup["mean"], setup["inv_std"], K_CH, 16, 1, obs_clip=CLIP, rules=SUPERVISION)
    for key in SUPERVISION:  # so is every section 4a rule (0: off, said explicitly)
        with pytest.raises(TypeError):
            RelayRules(**{k: v for k, v in SUPERVISION.items() if k != key})
    for key, bads in (("sup_pu", (-0.1, float("nan"), float("inf"), True, "1")),
                      ("il_pu", (-0.1, float("nan"), float("inf"))),
                      ("il_rel", (0.0, -0.1, 1.5, float("nan"), True)),
                      ("il_rise", (-0.1, float("nan"), float("inf"))), ("il_k", (-0.1, 1.5, float("nan"), True)),
                      ("il_v_hold", (-0.1, float("nan"), float("inf"))),
                      ("il_v_rise", (-0.01, float("nan"), float("inf"))),
                      ("bs_pu", (-0.1, float("nan"), float("inf"))),
                      ("bs_rise", (-0.1, 0.0, 1.1, float("nan"), float("inf"))),   # on: > 0 and >= bs_drop
                      ("bs_drop", (0.0, -0.1, 1.5, float("nan"), float("inf"))),
                      ("bs_k", (-0.1, 1.5, float("nan"), True)),
                      ("bs_delay", (0, -1, 2**31, 40.0, True, np.float32(40))),
                      ("dr_rel", (-0.1, 1.0, float("nan"), True)),
                      ("mc_on", (2, -1, 0.5, "1", np.float32(1), np.ones(1, int)))):
        for bad in bads:
            with pytest.raises(ExportError, match=key):
                RelayRules(**{**SUPERVISION, key: bad})
    # held as the tables' C types; from_mapping reads them back from a summary or a table set
    assert RULES.sup_pu == SUP and type(RULES.il_rel) is np.float32 and type(RULES.bs_delay) is int
    assert RelayRules(**{**SUPERVISION, "mc_on": True}).mc_on == 1 and type(RULES.mc_on) is int
    assert RelayRules.from_mapping({**SUPERVISION, "other": 1}) == RULES == RelayRules.from_mapping(_fields(setup))
    f = _fields(setup)
    assert (f["il_pu"], f["il_rel"], f["il_rise"], f["il_k"]) == (np.float32(1.7), np.float32(0.9), np.float32(1.3),
                                                                np.float32(1 / 64))
    assert (f["il_v_hold"], f["il_v_rise"]) == (np.float32(0.9), np.float32(0.02))
    assert (f["bs_pu"], f["bs_rise"], f["bs_drop"], f["bs_k"]) == (np.float32(0.4), np.float32(1.3), np.float32(1.15),
                                                                 np.float32(1 / 64))
    assert f["bs_delay"] == 192 and f["bs_delay"].dtype == np.dtype("<u4")
    # the backstop off (bs_pu 0): its rise may be 0 (the preset's backstop_rise) and the drop above it
    off = RelayRules(**dict(SUPERVISION, bs_pu=0.0, bs_rise=0.0, bs_drop=1.15, bs_delay=np.int64(64)))
    f = tables_fields(setup["params"], setup["mean"], setup["inv_std"], K_CH, 16, 1, obs_clip=CLIP, rules=off)
    assert (f["bs_pu"], f["bs_rise"], f["bs_drop"], f["bs_delay"]) == (0, 0, np.float32(1.15), 64)


def test_table_clip():
    assert f_bits(table_clip(24)) == f_bits(np.float32(24.0))
    assert table_clip(np.float32(0.1)).dtype == np.float32 and table_clip(0.1) == np.float32(0.1)
    assert table_clip(np.inf) == FLT_MAX == np.float32(float.fromhex("0x1.fffffep+127"))
    assert table_clip(1e300) == FLT_MAX  # rounds to inf in float32: no clip
    for bad in (0, -1.0, -np.inf, np.nan, "24", True, np.ones(2), None):
        with pytest.raises(ExportError, match="clip"):
            table_clip(bad)


def f_bits(x) -> int:
    return int(np.asarray(x, np.float32).view(np.uint32))


def _harness(relay: str) -> str:
    fmt = {
        "<u4": ("%u", "unsigned"),
        "<i4": ("%d", "int"),
        "i1": ("%d", "int"),
        "<f4": ("%a", "double"),
        "<f8": ("%a", "double"),
    }
    lines = [
        "#include <stdio.h>",
        "#include <string.h>",
        f'#include "rfw_tables_{relay}.h"',
        "static uint32_t crc_upd(uint32_t c, const void *p, size_t n) {",
        "    const unsigned char *b = (const unsigned char *)p; size_t i; int k;",
        "    c = ~c;",
        "    for (i = 0; i < n; i++) {",
        "        c ^= b[i];",
        "        for (k = 0; k < 8; k++) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));",
        "    }",
        "    return ~c;",
        "}",
        "int main(void) {",
        f"    const rfw_tables_t *t = rfw_tables_{relay}();",
        "    uint32_t crc = 0; size_t i;",
    ]
    for name, dt, shape in TABLE_LAYOUT:
        f, cast = fmt[dt]
        if name != "checksum":
            lines.append(f"    crc = crc_upd(crc, &t->{name}, sizeof t->{name});")
        if shape:
            n = int(np.prod(shape))
            ctype = {"<u4": "uint32_t", "<i4": "int32_t", "i1": "int8_t", "<f4": "float", "<f8": "double"}[dt]
            lines.append(f'    printf("{name}"); {{ const {ctype} *p = (const {ctype} *)&t->{name};')
            lines.append(f'      for (i = 0; i < {n}u; i++) printf(" {f}", ({cast})p[i]); }} printf("\\n");')
        else:
            lines.append(f'    printf("{name} {f}\\n", ({cast})t->{name});')
    lines += ['    printf("crc_c %u\\n", (unsigned)crc);', "    return 0;", "}"]
    return "\n".join(lines) + "\n"


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
def test_generated_tables_compile_and_match_python(setup, tmp_path):
    relay = "R5"
    h, c = generate_tables_c(
        relay, setup["params"], setup["mean"], setup["inv_std"], K_CH, 16, 2, "ckpt sha256 abc", obs_clip=CLIP,
        rules=RULES,
    )
    assert (
        h.startswith("/* nestrelay export: relay R5; ckpt sha256 abc */\n")
        and c.splitlines()[0] == h.splitlines()[0]
    )
    assert (
        "static const rfw_tables_t rfw_tables_R5_data" in c
        and "const rfw_tables_t *rfw_tables_R5(void);" in h
    )
    assert not re.search(r"20\d\d-\d\d-\d\d", h + c)  # no timestamp
    assert (h, c) == generate_tables_c(
        relay, setup["params"], setup["mean"], setup["inv_std"], K_CH, 16, 2, "ckpt sha256 abc", obs_clip=CLIP,
        rules=RULES,
    )
    (tmp_path / f"rfw_tables_{relay}.h").write_text(h)
    (tmp_path / f"rfw_tables_{relay}.c").write_text(c)
    (tmp_path / "main.c").write_text(_harness(relay))
    inc = ["-I", str(INCLUDE), "-I", str(tmp_path)]
    subprocess.run(
        ["gcc", *CFLAGS, *inc, "-c", f"rfw_tables_{relay}.c", "-o", "t.o"], cwd=tmp_path, check=True
    )
    subprocess.run(["gcc", *CFLAGS, *inc, "main.c", "t.o", "-o", "harness"], cwd=tmp_path, check=True)
    out = subprocess.run([str(tmp_path / "harness")], capture_output=True, text=True, check=True).stdout
    got = {ln.split()[0]: ln.split()[1:] for ln in out.splitlines()}
    f = _fields(setup, 16, 2)
    for name, dt, _shape in TABLE_LAYOUT:
        vals = got[name]
        if dt in ("<f4", "<f8"):
            c_arr = np.array([float.fromhex(v) for v in vals], dtype=dt)
            assert np.array_equal(
                c_arr.view(f"<u{c_arr.itemsize}"), f[name].reshape(-1).view(f"<u{c_arr.itemsize}")
            ), name
        else:
            assert np.array_equal(
                np.array([int(v) for v in vals], dtype=np.int64), f[name].reshape(-1).astype(np.int64)
            ), name
    assert int(got["crc_c"][0]) == int(f["checksum"]) == tables_checksum(f)
    with pytest.raises(ExportError):
        generate_tables_c("R-5", setup["params"], setup["mean"], setup["inv_std"], K_CH, 16, 2, "x", obs_clip=CLIP,
                          rules=RULES)
    with pytest.raises(ExportError):
        generate_tables_c("R5", setup["params"], setup["mean"], setup["inv_std"], K_CH, 16, 2, "a */ b", obs_clip=CLIP,
                          rules=RULES)


# ------------------------------------------------------------------------------------- manifest, pipeline


def test_manifest_hashes_and_verify(setup):
    arts = {"policy_R5.onnx": setup["float_onnx"], "policy_R5.int8.onnx": setup["qdq"]}
    versions = {"torch": "t", "onnx": "o", "onnxruntime": "r", "numpy": "n", "python": "p"}
    norm = {"mean": setup["mean"], "inv_std": setup["inv_std"]}
    text = build_manifest(arts, default_obs_spec(), norm, calibration_summary(setup["raw"]), versions)
    doc = json.loads(text)
    assert doc["observation"]["n_obs"] == 26 and len(doc["observation"]["features"]) == 26
    assert doc["calibration"]["n"] == N_PARITY and len(doc["calibration"]["max"]) == 26
    assert doc["normalization"]["mean"][0] == float(setup["mean"][0])
    assert doc["versions"] == versions
    for name, data in arts.items():
        verify_artifact(text, name, data)
    with pytest.raises(ExportError):
        verify_artifact(text, "policy_R5.onnx", setup["qdq"])
    with pytest.raises(ExportError):
        verify_artifact(doc, "nope", b"")
    assert text == build_manifest(arts, default_obs_spec(), norm, calibration_summary(setup["raw"]), versions)


def test_export_policy_pipeline(setup):
    raw = setup["raw"]
    norm = (setup["mean"], setup["inv_std"], CLIP)
    out = export_policy(
        "R5", WrappedQNet(setup["net"]), norm, raw[:6000], K_CH, 16, 1, "test", parity_obs_raw=raw, rules=RULES
    )
    assert sorted(out) == sorted(
        ["policy_R5.onnx", "policy_R5.int8.onnx", "rfw_tables_R5.h", "rfw_tables_R5.c", "summary_R5.json"]
    )
    assert out["policy_R5.onnx"] == setup["float_onnx"]
    assert out["policy_R5.int8.onnx"] == setup["qdq"]  # quantization is deterministic
    par = json.loads(out["summary_R5.json"])["parity"]
    assert par["n"] == N_PARITY and par["reference_eq_ort_outputs"] == par["outputs"] == N_PARITY * 11
    assert par["int8_float_action_agreement"] >= 0.95
    assert par["max_mismatch_ulp"] == 0 and par["mismatch_per_action"] == [0] * 11
    quant = json.loads(out["summary_R5.json"])["quantization"]
    assert quant["y_scale"][2] is None and quant["y_zp"] == [-128, -128, None]
    summary = json.loads(out["summary_R5.json"])
    assert summary["normalization"]["clip"] == float(CLIP)
    assert f"    .obs_clip = {float(CLIP).hex()}f" in out["rfw_tables_R5.c"].decode()
    # the relay's section 4a fields as the tables hold them (float32; the delay an integer)
    for key in ("sup_pu", "il_pu", "il_rel", "il_rise", "il_k", "il_v_hold", "il_v_rise", "bs_pu", "bs_rise",
                "bs_drop", "bs_k", "dr_rel"):
        assert summary[key] == float(np.float32(SUPERVISION[key])), key
    assert summary["bs_delay"] == 192 and type(summary["bs_delay"]) is int
    assert summary["mc_on"] == 1 and type(summary["mc_on"]) is int
    assert "    .mc_on = 1u" in out["rfw_tables_R5.c"].decode()
    assert "    .bs_delay = 192u" in out["rfw_tables_R5.c"].decode()
    # the summary rebuilds the very table set (the evaluation's firmware policies)
    from nestrelay.export_stage import _tables_from_qdq

    tables, _ = _tables_from_qdq(out["policy_R5.int8.onnx"], summary)
    assert int(tables["checksum"]) == quant["tables_checksum"] == tables.c_checksum()
    print("parity summary:", par)
    manifest = build_export_manifest({"R5": out})
    for name, data in out.items():
        verify_artifact(manifest, name, data)
    with pytest.raises(ExportError):
        export_policy("R5", setup["net"], norm, raw[:, :25], K_CH, 16, 1, "test", rules=RULES)


def test_normalizer_params_carry_the_clip(setup):
    class Like:  # ObsNormalizer-like
        mean, inv_std, clip = setup["mean"], setup["inv_std"], np.float32(3.5)

    class NoClip:
        mean, inv_std = setup["mean"], setup["inv_std"]

    m, s = setup["mean"], setup["inv_std"]
    assert normalizer_params(Like())[2] == 3.5
    assert normalizer_params(NoClip())[2] == np.inf
    assert normalizer_params({"mean": m, "inv_std": s, "clip": 7.0})[2] == 7.0
    assert normalizer_params({"mean": m, "inv_std": s})[2] == np.inf
    assert normalizer_params((m, s, torch.tensor(2.0)))[2] == 2.0
    assert normalizer_params([m, s])[2] == np.inf
    got = normalizer_arrays(Like())
    assert len(got) == 2 and np.array_equal(got[0], m) and np.array_equal(got[1], s)
    assert normalizer_params(Like()).step == 0.0 and normalizer_params((m, s, 2.0, 0.25)).step == 0.25
    assert normalizer_params({"mean": m, "inv_std": s, "clip": 7.0, "step": np.float32(0.5)}).step == 0.5
    for bad in ((m, s, 0.0), (m, s, np.nan), (m, s, -1.0), (m,), {"mean": m, "inv_std": s, "clip": "x"},
                (m, s, 2.0, -0.1), (m, s, 2.0, np.nan), (m, s, np.inf, 0.1), (m, s, 2.0, 0.1, 0)):
        with pytest.raises(ExportError):
            normalizer_params(bad)


def test_input_grid_fixes_the_input_quantization(setup):
    """A normalizer with the int8 input grid (step = clip / 127): the export fixes the input
    QuantizeLinear at scale step, zero point 0, and the float network's input is then exactly the
    dequantized int8 input, on every observation; the C firmware (no grid of its own) gives the same
    Q-values as the reference and ORT fed the gridded input."""
    from trainer.networks import ObsNormalizer, input_step

    step = input_step(CLIP, 127)
    assert step == np.float32(6.0 / 127)
    norm = ObsNormalizer(setup["mean"], setup["inv_std"], CLIP, step)
    raw = setup["raw"]
    arts = export_policy("R5", setup["net"], norm, raw[:6000], K_CH, 16, 1, "test", parity_obs_raw=raw, rules=RULES)
    qdq = arts["policy_R5.int8.onnx"]
    params = qdq_to_params(qdq)
    assert params.in_scale == step and params.in_zp == 0
    summary = json.loads(arts["summary_R5.json"])
    assert summary["normalization"]["step"] == float(step)
    xn_grid = norm.apply(raw)
    np.testing.assert_array_equal(xn_grid, normalize_obs(raw, setup["mean"], setup["inv_std"], CLIP, step))
    x_q = quantize_input(normalize_obs(raw, setup["mean"], setup["inv_std"], CLIP), params)  # the firmware's
    assert x_q.min() >= -127 and x_q.max() <= 127 and (np.abs(x_q) == 127).any()
    np.testing.assert_array_equal(quantize_input(xn_grid, params), x_q)
    np.testing.assert_array_equal(xn_grid, x_q.astype(np.float32) * step)  # equal values (-0 == 0)
    q_ref = reference_q(xn_grid, params)
    np.testing.assert_array_equal(q_ref.view(np.uint32), run_onnx(qdq, xn_grid).view(np.uint32))
    rfw = pytest.importorskip("firmware.rfw")
    f = tables_fields(params, setup["mean"], setup["inv_std"], K_CH, 16, 1, obs_clip=CLIP, rules=RULES)
    q_c, _ = rfw.policy(rfw.Tables.from_arrays({k: v for k, v in f.items() if k != "checksum"}), raw)
    np.testing.assert_array_equal(q_c.view(np.uint32), q_ref.view(np.uint32))


@pytest.mark.parametrize("clip", [CLIP, np.inf])
def test_c_tables_equal_reference_on_raw_observations(setup, clip):
    """Generated tables in the C firmware == the numpy reference of normalize, clip, quantize and the
    int8 MLP, from raw observations (clip = inf is stored as FLT_MAX: the same outputs)."""
    rfw = pytest.importorskip("firmware.rfw")
    raw = setup["raw"].copy()
    raw[:20] = np.float32(np.inf)
    raw[20:40] = np.float32(1e30)
    raw[40:60, :24] = np.float32(250.0)  # bolted-fault-sized magnitudes
    f = tables_fields(setup["params"], setup["mean"], setup["inv_std"], K_CH, 16, 1, obs_clip=clip, rules=RULES)
    assert f["obs_clip"] == table_clip(clip)
    T = rfw.Tables.from_arrays({k: v for k, v in f.items() if k != "checksum"})
    assert int(T["checksum"]) == int(f["checksum"]) == T.c_checksum()
    rfw.Firmware(T)  # rfw_init accepts it
    q_c, a_c = rfw.policy(T, raw)
    xn = normalize_obs(raw, setup["mean"], setup["inv_std"], clip)
    q_ref = reference_q(xn, setup["params"])
    assert q_c.dtype == np.float32
    np.testing.assert_array_equal(q_c.view(np.uint32), q_ref.view(np.uint32))
    np.testing.assert_array_equal(a_c, np.argmax(q_ref, axis=1))
    # and ORT's QDQ model on the same normalized inputs
    np.testing.assert_array_equal(q_c.view(np.uint32), run_onnx(setup["qdq"], xn).view(np.uint32))


def test_write_atomic(tmp_path):
    p = tmp_path / "sub" / "a.bin"
    write_atomic(p, b"one")
    write_atomic(p, "two")
    assert p.read_bytes() == b"two"
    assert [q.name for q in p.parent.iterdir()] == ["a.bin"]


def _teacher_q(raw: np.ndarray) -> np.ndarray:
    """Relay-like target Q-values: hold (0 / 10) when healthy, set a short counter for severe faults."""
    imax = raw[:, 18:21].max(axis=1)
    vmin = np.where(raw[:, 21:24] > 0, raw[:, 21:24], 9.0).min(axis=1)
    sev = np.clip((imax - 1.3) * 2 + (0.9 - vmin) * 3, -3, 3)
    act = np.arange(11)
    best_set = np.clip(9 - 3 * sev, 1, 9)[:, None]
    q = np.where(sev[:, None] > 0, -2.0 * np.abs(act - best_set), 0.0)
    q[:, 0] += np.where(sev <= 0, 5.0, -3.0)
    q[:, 10] += np.where(sev <= 0, 4.0, -5.0)
    return (q + 0.1 * raw[:, 25:26]).astype(np.float32)


def test_trained_net_int8_and_float_actions_agree():
    """A briefly trained net (margins between actions, like a learned policy) keeps its actions."""
    raw = synth_obs(20_000, seed=3)
    mean, inv_std = make_normalizer(raw)
    xn = normalize_obs(raw, mean, inv_std)
    target = _teacher_q(raw)
    net = make_net(1)
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    x_t, y_t = torch.from_numpy(xn[:12_000]), torch.from_numpy(target[:12_000])
    for _ in range(500):
        idx = torch.randint(0, 12_000, (512,))
        loss = ((net(x_t[idx]) - y_t[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    qdq = quantize_int8(export_float_onnx(net), xn[:12_000])
    held_out = xn[12_000:]
    ref_q = reference_q(held_out, qdq_to_params(qdq))
    assert np.array_equal(ref_q.view(np.uint32), run_onnx(qdq, held_out).view(np.uint32))
    agree = float(np.mean(np.argmax(ref_q, axis=1) == np.argmax(float_q(net, held_out), axis=1)))
    print(f"int8/float argmax agreement (trained net, held-out synthetic obs): {agree:.4f}")
    assert agree >= 0.99


def test_input_quantization_is_ort_quantizelinear_division(setup):
    """ORT's QuantizeLinear divides by the scale (a reciprocal multiply would differ); check the
    reference on random values and on exact half-way points and their neighbours."""
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    p = setup["params"]
    g = helper.make_graph(
        [helper.make_node("QuantizeLinear", ["x", "s", "z"], ["y"])],
        "q",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 26])],
        [helper.make_tensor_value_info("y", TensorProto.INT8, ["N", 26])],
        initializer=[
            numpy_helper.from_array(np.array(p.in_scale, np.float32), "s"),
            numpy_helper.from_array(np.array(p.in_zp, np.int8), "z"),
        ],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    sess = ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(5)
    k = rng.integers(-200, 200, 26 * 10_000)
    half = ((k + 0.5) * np.float64(p.in_scale)).astype(np.float32)
    near = np.nextafter(half, rng.choice([-np.inf, np.inf], half.shape).astype(np.float32))
    x = np.concatenate([rng.standard_normal(half.size).astype(np.float32) * 3, half, near]).reshape(-1, 26)
    assert np.array_equal(sess.run(None, {"x": x})[0], quantize_input(x, p))


def test_exports_the_trainers_qnetwork():
    networks = pytest.importorskip("trainer.networks")
    try:
        net = networks.QNetwork(n_obs=26, n_act=11, hidden=(128, 64))
        raw = synth_obs(3000, seed=7)
        norm = networks.ObsNormalizer.fit(raw, clip=4.0)
    except (AttributeError, TypeError) as e:  # the trainer's API moved: not this module's test
        pytest.skip(f"trainer.networks API differs: {e}")
    out = export_policy("R7", net, norm, raw, K_CH, 16, 1, "qnetwork", rules=RULES)
    summary = json.loads(out["summary_R7.json"])
    par = summary["parity"]
    assert par["reference_eq_ort_outputs"] == par["outputs"] == 3000 * 11
    assert summary["normalization"]["clip"] == 4.0


def test_same_operation_joins_countdown_and_reset_on_an_idle_counter():
    a = np.array([0, 10, 0, 10, 3, 3, 0])
    b = np.array([10, 0, 10, 10, 3, 4, 0])
    counter = np.array([0, 0, 5, 2, 0, 0, 1])
    assert same_operation(a, b, counter).tolist() == [True, True, False, True, True, False, True]


# --------------------------------------------------------------------------------------------- QAT


@pytest.fixture(scope="module")
def qat_policy():
    """A quantization-aware QNetwork (trainer/networks.py) trained briefly with autograd on relay-like
    target Q-values over the int8 input grid, exported through ``export_policy``; parity measured on
    held-out observations."""
    networks = pytest.importorskip("trainer.networks")
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        raw = synth_obs(20_000, seed=3)
        mean, inv_std = make_normalizer(raw[:8000])
        norm = networks.ObsNormalizer(mean, inv_std, CLIP, networks.input_step(CLIP, 127))
        xn = norm.apply(raw)
        target = torch.from_numpy(_teacher_q(raw))
        torch.manual_seed(1)
        net = networks.QNetwork(26, 11, (128, 64), qat=True)
        net.in_scale.fill_(float(norm.step))   # as DQNAgent sets it: the first bias rounds on the grid
        opt = torch.optim.Adam(net.parameters(), 3e-3)
        x_t = torch.from_numpy(xn[:12_000])
        gen = torch.Generator().manual_seed(0)
        for _ in range(250):
            idx = torch.randint(0, 12_000, (256,), generator=gen)
            loss = ((net(x_t[idx], observe=True) - target[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        arts = export_policy("R5", net, norm, raw[:12_000], K_CH, 16, 1, "qat", parity_obs_raw=raw[12_000:],
                             rules=RULES)
    finally:
        torch.set_num_threads(n_threads)
    return dict(net=net, norm=norm, raw=raw, xn=xn, arts=arts)


def test_qat_int8_model_equals_the_fake_quantized_network(qat_policy):
    """The int8 QDQ model (ORT, hidden scales fixed at the trained ones) computes what the QAT network's
    own forward pass computes: >= 99.9% equal greedy actions on held-out observations, and Q-values
    within 1e-4 on 99.9% of the outputs (the bias is rounded in training as ORT rounds it to int32;
    what remains is float32 summation: a pre-activation within an ulp of a rounding boundary flips a
    single hidden code, and one layer-2 code moves a Q-value by up to y_scale * max|w3|). The plain
    export of the same float weights (calibrated scales) is far from the trained network."""
    net, arts = qat_policy["net"], qat_policy["arts"]
    xn = qat_policy["xn"][12_000:]
    qdq = arts["policy_R5.int8.onnx"]
    params = qdq_to_params(qdq)
    scales = net.act_scales()
    assert [lp.y_scale for lp in params.layers[:2]] == scales and all(s is not None for s in scales)
    assert [lp.y_zp for lp in params.layers[:2]] == [-128, -128]
    # the bias codes training rounded to are ORT's int32 biases, layer by layer
    from trainer.networks import fake_quant_bias, layer_in_scales, weight_scales

    for lp, lin, s_x in zip(params.layers, net.net[0::2], layer_in_scales(net.in_scale, net.act_max), strict=True):
        s_w = weight_scales(lin.weight.detach().numpy())
        assert s_x == lp.x_scale and np.array_equal(s_w, lp.w_scale)
        b_fq = fake_quant_bias(lin.bias.detach().numpy(), s_x, s_w)
        assert np.array_equal(np.rint(b_fq / (np.float32(s_x) * s_w)).astype(np.int64), lp.b.astype(np.int64))
    q8, q_fq = run_onnx(qdq, xn), float_q(net, xn)
    assert np.array_equal(q8.view(np.uint32), reference_q(xn, params).view(np.uint32))
    agree = float(np.mean(np.argmax(q8, axis=1) == np.argmax(q_fq, axis=1)))
    d = np.abs(q8 - q_fq)
    print(f"QAT int8 vs fake-quantized forward: argmax {agree:.5f}, |dQ| quantiles 50/99/99.9/100% "
          f"{np.quantile(d, [0.5, 0.99, 0.999, 1.0]).round(5).tolist()}")
    assert agree >= 0.999
    assert np.quantile(d, 0.999) <= 1e-4
    summary = json.loads(arts["summary_R5.json"])
    assert summary["qat"] is True and summary["quantization"]["trained_y_scale"] == [float(s) for s in scales]
    assert summary["parity"]["int8_float_action_agreement"] == agree
    # without the trained scales (calibrated on the same observations) int8 is much further away
    plain = quantize_int8(export_float_onnx(net), qat_policy["xn"][:12_000], in_scale=qat_policy["norm"].step)
    d_plain = np.abs(run_onnx(plain, xn) - q_fq)
    assert [lp.y_scale for lp in qdq_to_params(plain).layers[:2]] != scales
    assert np.quantile(d_plain, 0.9) > 100 * max(np.quantile(d, 0.9), 1e-6)


def test_qat_float_onnx_is_the_float_shadow(qat_policy):
    """A QAT network's float ONNX model holds the plain float weights: equal to torch's forward with
    fake quantization off (``net.net``) within float32 rounding; the manifest flags the relay as QAT."""
    from export.pipeline import float_shadow

    net, arts = qat_policy["net"], qat_policy["arts"]
    xn = qat_policy["xn"][12_000:]
    assert float_shadow(net) is net.net and arts["policy_R5.onnx"] == export_float_onnx(net.net)
    np.testing.assert_allclose(run_onnx(arts["policy_R5.onnx"], xn), float_q(net.net, xn), rtol=1e-5, atol=1e-5)
    par = json.loads(arts["summary_R5.json"])["parity"]
    assert par["float_onnx_max_abs_vs_torch"] <= 1e-4     # Q-values up to ~10, float32 summation order
    assert par["int8_shadow_action_agreement"] < par["int8_float_action_agreement"]
    manifest = json.loads(build_export_manifest({"R5": arts}))
    assert manifest["qat"] == {"R5": True}
    assert json.loads(build_export_manifest({"R5": export_policy(
        "R5", make_net(0), (np.zeros(26), np.ones(26), CLIP), synth_obs(500), K_CH, 16, 1, "t",
        rules=RULES)}))["qat"] == {"R5": False}


def test_qat_export_refuses_other_hidden_scales(qat_policy, monkeypatch):
    """export_policy refuses a QDQ model whose hidden scales are not the checkpoint's (here: the
    quantizer ignoring the trained scales); quantize_int8 checks the scales it is given."""
    import export.pipeline as pipeline

    real = pipeline.quantize_int8
    monkeypatch.setattr(pipeline, "quantize_int8", lambda f, xn, in_scale=None, act_scales=None: real(f, xn, in_scale))
    with pytest.raises(ExportError, match="not the trained") as ei:
        export_policy("R5", qat_policy["net"], qat_policy["norm"], qat_policy["raw"][:3000], K_CH, 16, 1, "t",
                      rules=RULES)
    assert "\n" not in str(ei.value)
    f = export_float_onnx(qat_policy["net"])
    xn = qat_policy["xn"][:2000]
    for bad in ([0.1], [0.1, 0.0], [np.nan, 0.2], [0.1, 0.2, 0.3]):
        with pytest.raises(ExportError, match="scale"):
            real(f, xn, act_scales=bad)
    # None entries are calibrated: only the other layer is fixed
    p = qdq_to_params(real(f, xn, act_scales=[None, np.float32(0.75)]))
    assert p.layers[1].y_scale == np.float32(0.75) and p.layers[0].y_scale != qat_policy["net"].act_scales()[0]
