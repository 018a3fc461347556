"""Q network, observation normalizer and safe checkpoints.

- ``QNetwork``: MLP ``Linear(n_obs, 128) - ReLU - Linear(128, 64) - ReLU - Linear(64, n_act)`` on the
  *normalized* observation (the paper's Table IV).
- ``ObsNormalizer``: ``(obs - mean) * inv_std`` in float32, in that order, then a clip to
  ``[-clip, clip]`` (docs/relay_agent.md section 3a, "Network input"; the firmware repeats it).
- ``save_checkpoint`` / ``load_checkpoint``: ``<stem>.pt`` holds only tensors (network state dict and
  the normalizer arrays and clip) and loads with ``torch.load(weights_only=True)``; ``<stem>.json`` holds the
  architecture, the caller's metadata and the sha256 of the ``.pt``, verified on load.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

CHECKPOINT_FORMAT = "nestrelay-qnet-v1"


class QNetwork(nn.Module):
    """``Linear-ReLU-...-Linear`` MLP mapping a normalized observation (B, n_obs) to Q values (B, n_act)."""

    def __init__(self, n_obs: int = 26, n_act: int = 11, hidden: Sequence[int] = (128, 64)):
        super().__init__()
        self.n_obs, self.n_act, self.hidden = int(n_obs), int(n_act), tuple(int(h) for h in hidden)
        if self.n_obs < 1 or self.n_act < 1 or any(h < 1 for h in self.hidden):
            raise ValueError(f"bad QNetwork shape n_obs={n_obs} n_act={n_act} hidden={hidden}")
        layers: list[nn.Module] = []
        width = self.n_obs
        for h in self.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, self.n_act))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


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
        """``min(max((obs - mean) * inv_std, -clip), clip)`` in float32 (subtract, multiply, clip)."""
        x = np.asarray(obs, dtype=np.float32)
        y = (x - self.mean) * self.inv_std
        if np.isfinite(self.clip):  # inf: the clip is the identity (NaN stays NaN either way)
            np.minimum(np.maximum(y, -self.clip, out=y), self.clip, out=y)
        if self.step > 0:
            y = (np.rint(y / self.step) * self.step).astype(np.float32)
        return y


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
        "architecture": {"n_obs": net.n_obs, "n_act": net.n_act, "hidden": list(net.hidden)},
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
    except (OSError, ValueError, KeyError, TypeError) as e:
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
        net = QNetwork(arch["n_obs"], arch["n_act"], arch["hidden"])
        net.load_state_dict({k[4:]: v for k, v in state.items() if k.startswith("net.")})
        # checkpoints written before the clip existed have no "normalizer.clip": no clip (inf)
        # ... and those written before the input grid no "normalizer.step": no grid (0)
        clip = state["normalizer.clip"].item() if "normalizer.clip" in state else float("inf")
        step = state["normalizer.step"].item() if "normalizer.step" in state else 0.0
        normalizer = ObsNormalizer(state["normalizer.mean"].numpy(), state["normalizer.inv_std"].numpy(),
                                   clip, step)
    except Exception as e:  # noqa: BLE001 - any failure here means a bad file
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"checkpoint {pt}: cannot load weights ({msg})") from None
    if normalizer.n_obs != net.n_obs:
        raise ValueError(f"checkpoint {pt}: normalizer size {normalizer.n_obs} != n_obs {net.n_obs}")
    net.eval()
    return net, normalizer, doc.get("metadata", {})
