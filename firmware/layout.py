"""The rfw_tables_t layout (firmware/include/rfw_tables.h) in Python, without the compiled module.

One statement of the table set serves the export (which generates the C tables and their checksum)
and the cffi wrapper (which fills a struct at run time and checks these constants against the
compiled header).
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping

import numpy as np

TABLES_VERSION = 11 # 2: obs_clip (docs/relay_agent.md section 3a); 3: float output layer (section 3b);
#                    4: sup_pu, the overcurrent supervision (section 4a); 5: reset_interlock (ce86f2a only);
#                    6: il_pu, il_rel (the reset interlock, 4a); 7: il_rise, il_k (its pick-up on a rise);
#                    8: il_v_hold, il_v_rise (its voltage hold);
#                    9: bs_pu, bs_rise, bs_drop, bs_k, bs_delay (the step backstop, 4a);
#                    10: dr_rel (the decline reset, 4a); 11: mc_on (the monotone countdown, 4a)
N_CH, HISTORY, N_OBS, H1, H2, N_ACT, MAX_SPC = 6, 4, 26, 128, 64, 11, 64

# (field, little-endian dtype, shape) in rfw_tables_t order; the checksum covers all but the last.
FIELDS: tuple[tuple[str, str, tuple[int, ...]], ...] = (
    ("version", "<u4", ()),
    ("n_obs", "<u4", ()),
    ("h1", "<u4", ()),
    ("h2", "<u4", ()),
    ("n_act", "<u4", ()),
    ("samples_per_cycle", "<u4", ()),
    ("tick", "<u4", ()),
    ("k_ch", "<f8", (N_CH,)),
    ("sup_pu", "<f4", ()),    # overcurrent supervision level (pu; 0: off): below it the action is reset
    ("il_pu", "<f4", ()),     # reset interlock level (pu; 0: off): at or above it a reset needs a decline
    ("il_rel", "<f4", ()),    # the decline: below il_rel times the current HISTORY - 1 samples back
    ("il_rise", "<f4", ()),   # the rise it picks up on: il_rise times the slow reference (0: none needed)
    ("il_k", "<f4", ()),      # the reference's step per sample, in [0, 1]
    ("il_v_hold", "<f4", ()),  # no clearing seen under a voltage below it (pu; 0: off) ...
    ("il_v_rise", "<f4", ()),  # ... unless a phase voltage rose by more than this (pu) over the history
    ("bs_pu", "<f4", ()),     # step backstop level (pu; 0: off): at or above it and bs_rise times its ...
    ("bs_rise", "<f4", ()),   # ... slow reference it picks up (> 0 where on) ...
    ("bs_drop", "<f4", ()),   # ... and drops out below bs_drop times it (in (0, bs_rise] where on)
    ("bs_k", "<f4", ()),      # the reference's step per sample while not picked up, in [0, 1]
    ("bs_delay", "<u4", ()),  # samples picked up before it trips (>= 1 where on)
    ("dr_rel", "<f4", ()),    # decline reset ratio (0: off; in [0, 1))
    ("mc_on", "<u4", ()),     # monotone countdown (1: an armed count is never held or extended; 0: off)
    ("obs_mean", "<f4", (N_OBS,)),
    ("obs_inv_std", "<f4", (N_OBS,)),
    ("obs_clip", "<f4", ()),
    ("in_scale", "<f4", ()),
    ("in_zp", "<i4", ()),
    ("w1", "i1", (H1, N_OBS)),
    ("b1", "<i4", (H1,)),
    ("m1", "<f4", (H1,)),
    ("zp1", "<i4", ()),
    ("w2", "i1", (H2, H1)),
    ("b2", "<i4", (H2,)),
    ("m2", "<f4", (H2,)),
    ("zp2", "<i4", ()),
    ("w3", "i1", (N_ACT, H2)),
    ("b3", "<i4", (N_ACT,)),
    ("m3", "<f4", (N_ACT,)),  # output scale x_scale * w_scale[n]: q[n] = (float)acc[n] * m3[n]
    ("checksum", "<u4", ()),
)


def tables_checksum(fields: Mapping[str, np.ndarray], error=ValueError) -> int:
    """CRC-32 (zlib's, IEEE 802.3) of every field before ``checksum``, in struct order, as the
    little-endian bytes of each field (arrays row-major, no padding)."""
    crc = 0
    for name, dtype, shape in FIELDS[:-1]:
        a = np.array(fields[name], dtype=dtype, order="C")
        if a.shape != shape:
            raise error(f"table field {name}: shape {a.shape}, expected {shape}")
        crc = zlib.crc32(a.tobytes(order="C"), crc)
    return crc & 0xFFFFFFFF
