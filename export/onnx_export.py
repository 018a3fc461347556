"""Float ONNX export of a relay's Q-network: Gemm layers, opset 17, input "obs" [N, 26], output "q" [N, 11].

The graph is built directly from the Linear weights (Gemm with transB=1, so weights stay [out][in]),
which keeps the bytes deterministic (stable hashes) and the layer types fixed. The network input
is the *normalized* observation (the normalizer lives in the C tables and in the pipeline).
"""

from __future__ import annotations

import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from export.common import N_OBS, ExportError, linear_layers, one_line

OPSET = 17
INPUT_NAME = "obs"
OUTPUT_NAME = "q"


def export_float_onnx(net, n_obs: int = N_OBS) -> bytes:
    """Serialized float32 ONNX model of `net` (Linear/ReLU MLP, or a module with such a `.net`)."""
    layers = linear_layers(net)
    if layers[0][0].shape[1] != n_obs:
        raise ExportError(f"network takes {layers[0][0].shape[1]} inputs, expected n_obs={n_obs}")
    n_act = layers[-1][0].shape[0]
    nodes, inits = [], []
    x = INPUT_NAME
    for i, (w, b) in enumerate(layers, start=1):
        last = i == len(layers)
        wn, bn = f"fc{i}.weight", f"fc{i}.bias"
        inits += [numpy_helper.from_array(w, wn), numpy_helper.from_array(b, bn)]
        y = OUTPUT_NAME if last else f"fc{i}_out"
        nodes.append(helper.make_node("Gemm", [x, wn, bn], [y], name=f"fc{i}", alpha=1.0, beta=1.0, transB=1))
        if not last:
            r = f"relu{i}_out"
            nodes.append(helper.make_node("Relu", [y], [r], name=f"relu{i}"))
            y = r
        x = y
    graph = helper.make_graph(
        nodes,
        "nestrelay_qnetwork",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", n_obs])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", n_act])],
        initializer=inits,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="nestrelay.export"
    )
    model.ir_version = 8  # opset 17 <-> IR 8; keeps the file loadable by older runtimes
    onnx.checker.check_model(model, full_check=True)
    return model.SerializeToString()


def load_onnx(model: bytes | str | os.PathLike) -> onnx.ModelProto:
    """Parse an ONNX model from bytes or a path; ExportError (one line) if unreadable."""
    src = "<bytes>" if isinstance(model, bytes | bytearray) else str(model)
    try:
        if isinstance(model, bytes | bytearray):
            return onnx.load_model_from_string(bytes(model))
        with open(model, "rb") as f:
            return onnx.load_model_from_string(f.read())
    except OSError as e:
        raise ExportError(f"cannot read ONNX model {src}: {one_line(e)}") from None
    except Exception as e:  # protobuf DecodeError and friends
        raise ExportError(f"corrupt ONNX model {src}: {one_line(e)}") from None


def check_onnx(model: bytes | str | os.PathLike) -> onnx.ModelProto:
    """Load and validate an ONNX policy model; raises ExportError with one clear line if invalid."""
    src = "<bytes>" if isinstance(model, bytes | bytearray) else str(model)
    proto = load_onnx(model)
    try:
        onnx.checker.check_model(proto, full_check=True)
    except Exception as e:
        raise ExportError(f"invalid ONNX model {src}: {one_line(e)}") from None
    ins = [i.name for i in proto.graph.input]
    outs = [o.name for o in proto.graph.output]
    if INPUT_NAME not in ins or OUTPUT_NAME not in outs:
        raise ExportError(
            f"invalid ONNX policy {src}: expected input '{INPUT_NAME}' and output '{OUTPUT_NAME}', "
            f"got inputs {ins} outputs {outs}"
        )
    return proto


def ort_session_options(optimize: bool = True):
    """onnxruntime session options under which its int8 QGemm is the firmware's exact int32 arithmetic.

    On x86-64 CPUs without VNNI (AVX2 only, e.g. this project's AMD EPYC CI machines) MLAS's U8S8
    kernels multiply with ``vpmaddubsw``, which saturates the int16 sum of each pair of products, so
    the int8 model's Q-values differ from exact int32 accumulation in most outputs.
    ``session.x64quantprecision = 1`` makes ORT widen to int16 products there (slower, exact); on VNNI
    CPUs it changes nothing. One thread, so results and timings do not depend on the machine's cores."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    if not optimize:
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    so.intra_op_num_threads = 1
    so.add_session_config_entry("session.x64quantprecision", "1")
    return so


def run_onnx(model: bytes, xn: np.ndarray, optimize: bool = True) -> np.ndarray:
    """Run an ONNX policy with onnxruntime (CPU) on normalized observations (n, 26) -> (n, n_act)."""
    import onnxruntime as ort

    so = ort_session_options(optimize)
    try:
        sess = ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])
    except Exception as e:
        raise ExportError(f"onnxruntime cannot load model: {one_line(e)}") from None
    return sess.run([OUTPUT_NAME], {INPUT_NAME: np.ascontiguousarray(xn, dtype=np.float32)})[0]
