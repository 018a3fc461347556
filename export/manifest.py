"""Export manifest: sha256 of every artifact, observation spec, normalization, calibration, versions."""

from __future__ import annotations

import hashlib
import json
import platform

import numpy as np

from export.common import ExportError

MANIFEST_FORMAT = 1
CHANNELS = ("i_a", "i_b", "i_c", "v_a", "v_b", "v_c")


def sha256(data: bytes | str) -> str:
    return hashlib.sha256(data.encode("utf-8") if isinstance(data, str) else data).hexdigest()


def default_obs_spec(history: int = 4) -> dict:
    """The 26-feature observation of docs/relay_agent.md section 3 (oldest history step first)."""
    names = [
        f"{ch}[n-{history - 1 - k}]" if k < history - 1 else f"{ch}[n]"
        for k in range(history)
        for ch in CHANNELS
    ]
    names += ["breaker_closed", "counter"]
    return {
        "n_obs": len(names),
        "features": names,
        "units": "per unit (RMS magnitude of a one-cycle DFT); breaker 0/1; counter 0..9",
        "dtype": "float32",
        "network_input": "normalized and clipped: xn = min(max((obs - mean) * inv_std, -clip), clip), "
        "float32 (docs/relay_agent.md section 3a)",
        "n_act": 11,
        "actions": "0 countdown, 1..9 set counter, 10 reset",
    }


def calibration_summary(obs: np.ndarray) -> dict:
    """n and per-feature min / max / mean (float32 values as exact Python floats)."""
    obs = np.asarray(obs, dtype=np.float32)
    if obs.ndim != 2 or len(obs) == 0:
        raise ExportError(f"calibration observations must be a non-empty 2-D array, got shape {obs.shape}")
    return {
        "n": int(len(obs)),
        "min": [float(v) for v in obs.min(axis=0)],
        "max": [float(v) for v in obs.max(axis=0)],
        "mean": [float(v) for v in obs.astype(np.float64).mean(axis=0)],
    }


def tool_versions() -> dict:
    import onnx
    import onnxruntime
    import torch

    return {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "onnxruntime": onnxruntime.__version__,
    }


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if hasattr(x, "detach"):  # torch tensor
        return _jsonable(x.detach().cpu().numpy())
    return x


def build_manifest(
    artifacts: dict[str, bytes],
    obs_spec: dict,
    normalization,
    calibration_summary: dict,
    versions: dict | None = None,
    extra: dict | None = None,
) -> str:
    """Manifest JSON text (sorted keys, no timestamp): {"artifacts": {name: {"sha256", "bytes"}}, ...}."""
    arts = {}
    for name in sorted(artifacts):
        data = artifacts[name]
        if isinstance(data, str):
            data = data.encode("utf-8")
        arts[name] = {"sha256": sha256(data), "bytes": len(data)}
    doc = {
        "format": MANIFEST_FORMAT,
        "artifacts": arts,
        "observation": _jsonable(obs_spec),
        "normalization": _jsonable(normalization),
        "calibration": _jsonable(calibration_summary),
        "versions": _jsonable(versions if versions is not None else tool_versions()),
    }
    if extra:
        doc.update(_jsonable(extra))
    return json.dumps(doc, indent=2, sort_keys=True) + "\n"


def verify_artifact(manifest: str | dict, name: str, data: bytes | str) -> None:
    """Raise ExportError unless `data` is the artifact `name` the manifest records (by sha256); also
    where the manifest is not JSON or not of the form build_manifest writes."""
    try:
        doc = json.loads(manifest) if isinstance(manifest, str | bytes) else manifest
    except ValueError as exc:
        raise ExportError(f"manifest is not JSON: {exc}") from None
    arts = doc.get("artifacts") if isinstance(doc, dict) else None
    entry = arts.get(name) if isinstance(arts, dict) else None
    if entry is None:
        raise ExportError(f"manifest has no artifact named {name!r}")
    if not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str):
        raise ExportError(f"manifest entry of artifact {name!r} has no sha256 string")
    got = sha256(data)
    if got != entry["sha256"]:
        raise ExportError(
            f"artifact {name}: sha256 {got[:16]}... does not match the manifest's {entry['sha256'][:16]}..."
        )
