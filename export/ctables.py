"""C table set (rfw_tables_t, firmware/include/rfw_tables.h) generated from the folded QDQ model.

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


def _check_backstop(bs_pu, bs_rise, bs_drop, bs_k, bs_delay) -> None:
    """ExportError unless the step backstop's fields are ones the firmware accepts (section 4a):
    ``bs_pu`` finite >= 0 (0: off), ``bs_rise`` finite >= 0, ``bs_drop`` finite > 0, ``bs_k`` in [0, 1],
    ``bs_delay`` an integer in 1..2**31 - 1 (the firmware's timer is int32); where on, ``bs_rise`` > 0
    and ``bs_drop`` <= ``bs_rise`` (float32 values)."""
    level, rise, drop = np.float32(bs_pu), np.float32(bs_rise), np.float32(bs_drop)
    if not (np.isfinite(level) and level >= 0):
        raise ExportError(f"bs_pu {bs_pu} must be a finite number >= 0 (0: off)")
    if not (np.isfinite(rise) and rise >= 0):
        raise ExportError(f"bs_rise {bs_rise} must be a finite number >= 0")
    if not (np.isfinite(drop) and drop > 0):
        raise ExportError(f"bs_drop {bs_drop} must be a finite number > 0")
    if isinstance(bs_k, bool | np.bool_) or not 0 <= np.float32(bs_k) <= 1:
        raise ExportError(f"bs_k {bs_k!r} must be a number in [0, 1]")
    if (isinstance(bs_delay, bool | np.bool_) or not isinstance(bs_delay, int | np.integer)
            or not 1 <= bs_delay <= 2**31 - 1):
        raise ExportError(f"bs_delay {bs_delay!r} must be an integer in 1..{2**31 - 1} (samples)")
    if level > 0 and not 0 < drop <= rise:
        raise ExportError(f"bs_rise {bs_rise} and bs_drop {bs_drop}: the step backstop on (bs_pu {bs_pu}) "
                          "needs 0 < bs_drop <= bs_rise")


def tables_fields(
    params: QuantParams,
    normalizer_mean,
    normalizer_inv_std,
    k_ch,
    samples_per_cycle: int,
    tick: int,
    *,
    obs_clip,
    sup_pu: float,
    il_pu: float,
    il_rel: float,
    il_rise: float,
    il_k: float,
    il_v_hold: float,
    il_v_rise: float,
    bs_pu: float,
    bs_rise: float,
    bs_drop: float,
    bs_k: float,
    bs_delay: int,
    dr_rel: float,
) -> OrderedDict[str, np.ndarray]:
    """Every rfw_tables_t field in struct order (numpy arrays of the C types), checksum last.
    ``obs_clip``: the normalizer's clip (``table_clip``: inf is stored as FLT_MAX); ``sup_pu``: the
    relay's overcurrent supervision level (docs/relay_agent.md section 4a; 0: off), stored as float32;
    ``il_pu``, ``il_rel``, ``il_rise``, ``il_k``, ``il_v_hold``, ``il_v_rise``: the reset interlock's level
    (0: off), decline ratio, rise (0: none needed), reference step per sample, voltage hold (pu; 0: off)
    and the voltage recovery that releases it (pu) (section 4a), stored as float32; ``bs_pu``,
    ``bs_rise``, ``bs_drop``, ``bs_k``, ``bs_delay``: the step backstop's level (0: off), pick-up and
    drop-out rises over its reference, reference step per sample (float32) and delay (samples, uint32)
    (section 4a, the step backstop); ``dr_rel``: the decline reset's ratio (0: off; in [0, 1)), float32."""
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
    for name, level in (("sup_pu", sup_pu), ("il_pu", il_pu), ("il_rise", il_rise), ("il_v_hold", il_v_hold)):
        if not (np.isfinite(np.float32(level)) and np.float32(level) >= 0):
            raise ExportError(f"{name} {level} must be a finite number >= 0 (0: off)")
    if not (np.isfinite(np.float32(il_v_rise)) and np.float32(il_v_rise) >= 0):
        raise ExportError(f"il_v_rise {il_v_rise} must be a finite number >= 0")
    if isinstance(il_rel, bool | np.bool_) or not 0 < np.float32(il_rel) <= 1:
        raise ExportError(f"il_rel {il_rel!r} must be a number in (0, 1]")
    if isinstance(il_k, bool | np.bool_) or not 0 <= np.float32(il_k) <= 1:
        raise ExportError(f"il_k {il_k!r} must be a number in [0, 1]")
    _check_backstop(bs_pu, bs_rise, bs_drop, bs_k, bs_delay)
    if isinstance(dr_rel, bool | np.bool_) or not 0 <= np.float32(dr_rel) < 1:
        raise ExportError(f"dr_rel {dr_rel!r} must be a number in [0, 1) (0: off)")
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
        "sup_pu": np.float32(sup_pu),
        "il_pu": np.float32(il_pu),
        "il_rel": np.float32(il_rel),
        "il_rise": np.float32(il_rise),
        "il_k": np.float32(il_k),
        "il_v_hold": np.float32(il_v_hold),
        "il_v_rise": np.float32(il_v_rise),
        "bs_pu": np.float32(bs_pu),
        "bs_rise": np.float32(bs_rise),
        "bs_drop": np.float32(bs_drop),
        "bs_k": np.float32(bs_k),
        "bs_delay": int(bs_delay),
        "dr_rel": np.float32(dr_rel),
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
    sup_pu: float,
    il_pu: float,
    il_rel: float,
    il_rise: float,
    il_k: float,
    il_v_hold: float,
    il_v_rise: float,
    bs_pu: float,
    bs_rise: float,
    bs_drop: float,
    bs_k: float,
    bs_delay: int,
    dr_rel: float,
) -> tuple[str, str]:
    """(header text of rfw_tables_<relay>.h, source text of rfw_tables_<relay>.c)."""
    if not _C_RELAY.match(relay):
        raise ExportError(f"relay name {relay!r} is not a C identifier")
    fields = tables_fields(
        params, normalizer_mean, normalizer_inv_std, k_ch, samples_per_cycle, tick, obs_clip=obs_clip,
        sup_pu=sup_pu, il_pu=il_pu, il_rel=il_rel, il_rise=il_rise, il_k=il_k, il_v_hold=il_v_hold,
        il_v_rise=il_v_rise, bs_pu=bs_pu, bs_rise=bs_rise, bs_drop=bs_drop, bs_k=bs_k, bs_delay=bs_delay, dr_rel=dr_rel,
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
