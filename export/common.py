"""Shared pieces of the export package: the error type, atomic writes, layer extraction."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

N_OBS = 26
N_ACT = 11


class ExportError(ValueError):
    """An export input or artifact is unusable; the message is one line naming what was wrong (the
    CLI, nestrelay/export_stage.py, reports it as the user's error)."""


def one_line(msg: object) -> str:
    """First non-empty line of a message (ORT/onnx errors are often multi-line)."""
    for line in str(msg).splitlines():
        if line.strip():
            return line.strip()
    return str(msg).strip() or type(msg).__name__


def write_atomic(path: str | os.PathLike, data: bytes | str) -> None:
    """Write `data` to `path` atomically: a temporary file in the same directory, then os.replace."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(data, str):
        data = data.encode("utf-8")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def linear_layers(net) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (weight [out, in] float32, bias [out] float32) of an MLP Linear-ReLU-...-Linear.

    Accepts an nn.Sequential-like module of Linear/ReLU layers, or a module exposing one as `.net`
    (the trainer's QNetwork). Anything else (other layer types, a ReLU at the end, two Linear layers
    in a row) is refused with ExportError.
    """
    import torch.nn as nn

    seq = net.net if isinstance(getattr(net, "net", None), nn.Module) else net
    if not isinstance(seq, nn.Module):
        raise ExportError(f"cannot export {type(net).__name__}: not a torch module")
    leaves = [m for m in seq.modules() if not list(m.children())]
    leaves = [m for m in leaves if not isinstance(m, nn.Identity | nn.Dropout)]
    kinds = ["L" if isinstance(m, nn.Linear) else "R" if isinstance(m, nn.ReLU) else "?" for m in leaves]
    pattern = "".join(kinds)
    if "?" in pattern or not pattern or pattern != "LR" * (len(pattern) // 2) + "L":
        names = ", ".join(type(m).__name__ for m in leaves)
        raise ExportError(
            f"cannot export {type(net).__name__}: expected Linear/ReLU/.../Linear, got [{names}]"
        )
    out = []
    for m in leaves:
        if isinstance(m, nn.Linear):
            w = m.weight.detach().cpu().numpy().astype(np.float32)
            b = (
                m.bias.detach().cpu().numpy().astype(np.float32)
                if m.bias is not None
                else np.zeros(w.shape[0], np.float32)
            )
            out.append((np.ascontiguousarray(w), np.ascontiguousarray(b)))
    for (w0, _), (w1, _) in zip(out, out[1:], strict=False):
        if w1.shape[1] != w0.shape[0]:
            raise ExportError(f"layer shapes do not chain: {w0.shape} then {w1.shape}")
    return out
