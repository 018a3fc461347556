"""C table set (rfw_tables_t, firmware/include/rfw_tables.h) generated from the folded QDQ model.

`RelayRules` holds a relay's section 4a rules (docs/relay_agent.md) beside its network, checked once.
`tables_fields` gives every struct field, in struct order, as a numpy array of the field's C type
(scalars 0-d); `tables_checksum` is zlib.crc32 over all fields but `checksum`, each as its
little-endian bytes, arrays row-major, no padding. `generate_tables_c` renders the header and the
source of one relay's table set; floats are written as C99 hexadecimal literals (exact).
Layers 1 and 2 carry their int8 requantization (m, zp); layer 3 has float output, its ``m3`` is the
output scale x_scale * w_scale[n] (docs/relay_agent.md section 3b).
"""

from __future__ import annotations

import re
from collections import OrderedDict
from dataclasses import dataclass
from dataclasses import fields as dataclass_fields

import numpy as np

from export.common import ExportError
from export.quantize import QuantParams
from firmware.layout import FIELDS, H1, H2, MAX_SPC, N_ACT, N_CH, N_OBS, TABLES_VERSION
from firmware.layout import tables_checksum as layout_checksum

# The layout is the firmware's (one statement of rfw_tables_t); the generator reuses it.
TABLE_LAYOUT = list(FIELDS)

_C_RELAY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
FLT_MAX = np.finfo(np.float32).max


def table_clip(clip) -> np.float32:
    """The float32 ``obs_clip`` of a table set from a normalizer's clip (docs/relay_agent.md section 3a):
    > 0, not NaN; ``inf`` (no clip) is stored as FLT_MAX, the same map on every non-NaN input."""
    bad = ExportError(f"normalizer clip must be a number > 0 (inf: no clip), got {clip!r}")
    if isinstance(clip, bool | str | bytes) or np.ndim(clip) != 0:
        raise bad
    try:
        with np.errstate(over="ignore"):  # above FLT_MAX: inf, no clip
            c = np.float32(clip)
    except (TypeError, ValueError):
        raise bad from None
    if not c > 0:
        raise bad
    return np.float32(FLT_MAX) if np.isinf(c) else c


def _arr(value, dtype, shape, name):
    a = np.asarray(value)
    if a.shape != shape:
        raise ExportError(f"table field {name}: shape {a.shape}, expected {shape}")
    if np.issubdtype(np.dtype(dtype), np.floating):
        if not np.isfinite(a).all():
            raise ExportError(f"table field {name}: NaN or Inf")
        out = a.astype(dtype)
    else:
        info = np.iinfo(np.dtype(dtype))
        ai = a.astype(np.int64)
        if not np.array_equal(ai, a) or ai.min(initial=0) < info.min or ai.max(initial=0) > info.max:
            raise ExportError(f"table field {name}: values do not fit {np.dtype(dtype).name}")
        out = ai.astype(dtype)
    return np.array(out, dtype=dtype, order="C")  # (ascontiguousarray would make 0-d arrays 1-d)


def tables_checksum(fields) -> int:
    """CRC-32 (zlib) over every field except `checksum`, in TABLE_LAYOUT order, little-endian bytes."""
    return layout_checksum(fields, error=ExportError)


def _number(name: str, v, ok, what: str) -> np.float32:
    """float32 of ``v``, ExportError naming ``name`` unless it is one number (not a bool; 0-d arrays
    too) ``ok`` accepts."""
    a = np.asarray(v)
    if a.ndim != 0 or a.dtype.kind not in "iuf":
        raise ExportError(f"{name} {v!r} must be {what}")
    x = np.float32(a)
    if not ok(x):
        raise ExportError(f"{name} {v!r} must be {what}")
    return x


def _level(x) -> bool:
    return bool(np.isfinite(x) and x >= 0)


def _ratio(x) -> bool:
    return bool(0 <= x <= 1)


@dataclass(frozen=True)
class RelayRules:
    """The rules a relay's tables hold beside its network (docs/relay_agent.md section 4a), every one
    required (0: off, said explicitly) and held as the tables' C types (float32; ``bs_delay`` and
    ``mc_on`` int).
    Checked on construction: ExportError naming the field unless the firmware accepts it.

    - ``sup_pu``: the overcurrent supervision level (pu; 0: off), finite >= 0.
    - The reset interlock: ``il_pu`` its level (0: off), ``il_rel`` its decline ratio in (0, 1],
      ``il_rise`` the rise it picks up on (0: none needed), ``il_k`` its reference step per sample in
      [0, 1], ``il_v_hold`` its voltage hold (pu; 0: off), ``il_v_rise`` the voltage recovery that
      releases it (pu); levels finite >= 0.
    - The step backstop: ``bs_pu`` its level (0: off), ``bs_rise`` and ``bs_drop`` its pick-up and
      drop-out rises over its reference (finite, >= 0 and > 0; where on 0 < bs_drop <= bs_rise),
      ``bs_k`` its reference step per sample in [0, 1], ``bs_delay`` its delay in samples, an integer
      in 1..2**31 - 1 (the firmware's timer is int32).
    - ``dr_rel``: the decline reset's ratio in [0, 1) (0: off).
    - ``mc_on``: the monotone countdown, 1 (on: an armed count is never held or extended) or 0 (off).
    """

    sup_pu: float
    il_pu: float
    il_rel: float
    il_rise: float
    il_k: float
    il_v_hold: float
    il_v_rise: float
    bs_pu: float
    bs_rise: float
    bs_drop: float
    bs_k: float
    bs_delay: int
    dr_rel: float
    mc_on: int

    def __post_init__(self) -> None:
        level = "a finite number >= 0 (0: off)"
        checks = {"sup_pu": (_level, level), "il_pu": (_level, level), "il_rise": (_level, level),
                  "il_v_hold": (_level, level), "il_v_rise": (_level, "a finite number >= 0"),
                  "il_rel": (lambda x: 0 < x <= 1, "a number in (0, 1]"), "il_k": (_ratio, "a number in [0, 1]"),
                  "bs_pu": (_level, level), "bs_rise": (_level, "a finite number >= 0"),
                  "bs_drop": (lambda x: bool(np.isfinite(x) and x > 0), "a finite number > 0"),
                  "bs_k": (_ratio, "a number in [0, 1]"),
                  "dr_rel": (lambda x: 0 <= x < 1, "a number in [0, 1) (0: off)")}
        for name, (ok, what) in checks.items():
            object.__setattr__(self, name, _number(name, getattr(self, name), ok, what))
        d = np.asarray(self.bs_delay)
        if d.ndim != 0 or d.dtype.kind not in "iu" or not 1 <= d <= 2**31 - 1:
            raise ExportError(f"bs_delay {self.bs_delay!r} must be an integer in 1..{2**31 - 1} (samples)")
        object.__setattr__(self, "bs_delay", int(d))
        m = np.asarray(self.mc_on)
        if m.ndim != 0 or m.dtype.kind not in "biu" or m not in (0, 1):
            raise ExportError(f"mc_on {self.mc_on!r} must be 0 (off) or 1 (on)")
        object.__setattr__(self, "mc_on", int(m))
        if self.bs_pu > 0 and not 0 < self.bs_drop <= self.bs_rise:
            raise ExportError(f"bs_rise {self.bs_rise} and bs_drop {self.bs_drop}: the step backstop on "
                              f"(bs_pu {self.bs_pu}) needs 0 < bs_drop <= bs_rise")

    @classmethod
    def from_mapping(cls, m) -> RelayRules:
        """The rules from a mapping holding every field (an export summary, a table set); other keys ignored."""
        return cls(**{f.name: m[f.name] for f in dataclass_fields(cls)})

    def as_dict(self) -> dict:
        """``{field: value}`` in field order (float32, ``bs_delay`` and ``mc_on`` int)."""
        return {f.name: getattr(self, f.name) for f in dataclass_fields(self)}


def tables_fields(
    params: QuantParams,
    normalizer_mean,
    normalizer_inv_std,
    k_ch,
    samples_per_cycle: int,
    tick: int,
    *,
    obs_clip,
    rules: RelayRules,
) -> OrderedDict[str, np.ndarray]:
    """Every rfw_tables_t field in struct order (numpy arrays of the C types), checksum last.
    ``obs_clip``: the normalizer's clip (``table_clip``: inf is stored as FLT_MAX); ``rules``: the
    relay's section 4a rules (docs/relay_agent.md), stored as they are held."""
    if params.shapes != (N_OBS, H1, H2, N_ACT):
        raise ExportError(
            f"network shapes {params.shapes} do not match the firmware's {(N_OBS, H1, H2, N_ACT)}"
        )
    if not 1 <= int(samples_per_cycle) <= MAX_SPC:
        raise ExportError(f"samples_per_cycle {samples_per_cycle} outside 1..{MAX_SPC}")
    if int(tick) < 1:
        raise ExportError(f"tick {tick} must be >= 1")
    if np.asarray(k_ch).shape != (N_CH,) or np.any(np.asarray(k_ch, np.float64) < 0):
        raise ExportError(f"k_ch must be {N_CH} non-negative float64 values")
    if not isinstance(rules, RelayRules):
        raise ExportError(f"rules must be a RelayRules, got {type(rules).__name__}")
    l1, l2, l3 = params.layers
    if l1.float_output or l2.float_output or not l3.float_output:
        raise ExportError("the hidden layers must have int8 outputs and the last layer float output")
    if l2.x_zp != l1.y_zp or l3.x_zp != l2.y_zp or l1.x_zp != params.in_zp:
        raise ExportError("quantization zero points do not chain between layers")
    values = {
        "version": TABLES_VERSION,
        "n_obs": N_OBS,
        "h1": H1,
        "h2": H2,
        "n_act": N_ACT,
        "samples_per_cycle": int(samples_per_cycle),
        "tick": int(tick),
        "k_ch": np.asarray(k_ch, np.float64),
        **rules.as_dict(),
        "obs_mean": np.asarray(normalizer_mean, np.float32).reshape(-1),
        "obs_inv_std": np.asarray(normalizer_inv_std, np.float32).reshape(-1),
        "obs_clip": table_clip(obs_clip),
        "in_scale": np.float32(params.in_scale),
        "in_zp": params.in_zp,
        "w1": l1.w,
        "b1": l1.b,
        "m1": l1.multiplier,
        "zp1": l1.y_zp,
        "w2": l2.w,
        "b2": l2.b,
        "m2": l2.multiplier,
        "zp2": l2.y_zp,
        "w3": l3.w,
        "b3": l3.b,
        "m3": l3.multiplier,  # output scale float32(x_scale * w_scale[n]): q = (float)acc * m3[n]
    }
    fields: OrderedDict[str, np.ndarray] = OrderedDict()
    for name, dtype, shape in TABLE_LAYOUT:
        if name != "checksum":
            fields[name] = _arr(values[name], dtype, shape, name)
    fields["checksum"] = np.asarray(tables_checksum(fields), dtype="<u4")
    return fields


# ---------------------------------------------------------------------------------------------
# C rendering


def _c_scalar(v, dtype: str) -> str:
    k = np.dtype(dtype)
    if k.kind == "f":
        s = float(v).hex()
        return s + "f" if k.itemsize == 4 else s
    i = int(v)
    if k.kind == "u":
        return f"{i}u"
    if i == -(2**31):
        return "(-2147483647 - 1)"
    return str(i)


def _c_value(a: np.ndarray, dtype: str, indent: str, per_line: int) -> str:
    if a.ndim == 0:
        return _c_scalar(a, dtype)
    if a.ndim == 1:
        items = [_c_scalar(x, dtype) for x in a]
        lines = [", ".join(items[i : i + per_line]) for i in range(0, len(items), per_line)]
        inner = (",\n" + indent + "    ").join(lines)
        return "{\n" + indent + "    " + inner + "\n" + indent + "}"
    rows = [_c_value(r, dtype, indent + "    ", per_line) for r in a]
    return "{\n" + indent + "    " + (",\n" + indent + "    ").join(rows) + "\n" + indent + "}"


def _provenance_line(relay: str, provenance: str) -> str:
    text = " ".join(str(provenance).split())
    if "*/" in text or "/*" in text:
        raise ExportError("provenance text must not contain C comment delimiters")
    return f"/* nestrelay export: relay {relay}; {text} */"


def generate_tables_c(
    relay: str,
    params: QuantParams,
    normalizer_mean,
    normalizer_inv_std,
    k_ch,
    samples_per_cycle: int,
    tick: int,
    provenance: str,
    *,
    obs_clip,
    rules: RelayRules,
) -> tuple[str, str]:
    """(header text of rfw_tables_<relay>.h, source text of rfw_tables_<relay>.c)."""
    if not _C_RELAY.match(relay):
        raise ExportError(f"relay name {relay!r} is not a C identifier")
    fields = tables_fields(
        params, normalizer_mean, normalizer_inv_std, k_ch, samples_per_cycle, tick, obs_clip=obs_clip, rules=rules
    )
    prov = _provenance_line(relay, provenance)
    guard = f"RFW_TABLES_{relay.upper()}_H"
    header = (
        f"{prov}\n"
        f"#ifndef {guard}\n#define {guard}\n\n"
        '#include "rfw_tables.h"\n\n'
        f"/* The table set of relay {relay} (version {TABLES_VERSION}, checksum "
        f"0x{int(fields['checksum']):08x}). */\n"
        f"const rfw_tables_t *rfw_tables_{relay}(void);\n\n"
        f"#endif /* {guard} */\n"
    )
    per_line = {"i1": 16, "<i4": 8, "<f4": 4, "<f8": 2, "<u4": 8}
    body = []
    for name, dtype, _shape in TABLE_LAYOUT:
        body.append(f"    .{name} = {_c_value(fields[name], dtype, '    ', per_line[dtype])}")
    source = (
        f"{prov}\n"
        f'#include "rfw_tables_{relay}.h"\n\n'
        f"#if RFW_TABLES_VERSION != {TABLES_VERSION}u\n"
        f'#error "rfw_tables.h version differs from the generator (version {TABLES_VERSION})"\n'
        "#endif\n\n"
        f"static const rfw_tables_t rfw_tables_{relay}_data = {{\n" + ",\n".join(body) + "\n};\n\n"
        f"const rfw_tables_t *rfw_tables_{relay}(void)\n{{\n    return &rfw_tables_{relay}_data;\n}}\n"
    )
    return header, source
