"""Python binding of the relay firmware (cffi, API mode): table sets, the full relay, the policy and
the front end / counter machine on their own.

The compiled module ``firmware._rfw`` is built by the package install (setup.py, cffi_modules) or, if
it is missing or older than the C sources, here on first import (in place under firmware/).

The policy's output is float32 Q-values (docs/relay_agent.md section 3b: int8 hidden layers, float
output layer q[n] = (float)acc[n] * m3[n]); the action is the first index of their maximum.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from firmware import layout
from firmware.build_cffi import RFW

_mod = RFW.load()
ffi = _mod.ffi
lib = _mod.lib

N_CH, HISTORY, N_OBS = layout.N_CH, layout.HISTORY, layout.N_OBS
H1, H2, N_ACT, MAX_SPC = layout.H1, layout.H2, layout.N_ACT, layout.MAX_SPC
TABLES_VERSION = layout.TABLES_VERSION
FIELDS = layout.FIELDS
_compiled = (lib.RFW_N_CH, lib.RFW_HISTORY, lib.RFW_N_OBS, lib.RFW_H1, lib.RFW_H2, lib.RFW_N_ACT, lib.RFW_MAX_SPC,
             lib.RFW_TABLES_VERSION)
if _compiled != (N_CH, HISTORY, N_OBS, H1, H2, N_ACT, MAX_SPC, TABLES_VERSION):
    raise ImportError(f"firmware/layout.py does not match the compiled rfw_tables.h {_compiled}")
SUPPORTED_SPC = (8, 12, 16, 20, 24, 32, 48, 64)

STATUS_NAMES = {
    lib.RFW_OK: "RFW_OK",
    lib.RFW_E_NULL: "RFW_E_NULL",
    lib.RFW_E_VERSION: "RFW_E_VERSION",
    lib.RFW_E_SHAPE: "RFW_E_SHAPE",
    lib.RFW_E_CHECKSUM: "RFW_E_CHECKSUM",
    lib.RFW_E_PARAM: "RFW_E_PARAM",
    lib.RFW_E_ACTION: "RFW_E_ACTION",
    lib.RFW_E_STATE: "RFW_E_STATE",
}
_STATUS_TEXT = {
    "RFW_E_NULL": "a required pointer is NULL",
    "RFW_E_VERSION": f"table-set version is not {TABLES_VERSION}",
    "RFW_E_SHAPE": "table shapes or samples_per_cycle do not match the firmware",
    "RFW_E_CHECKSUM": "checksum does not match the table contents (corrupted table set)",
    "RFW_E_PARAM": "invalid parameter or table value",
    "RFW_E_ACTION": "action outside 0..10",
    "RFW_E_STATE": "state not initialised/prefilled, or initialised with another table set",
}


class FirmwareError(RuntimeError):
    """A firmware call returned a status other than RFW_OK; ``.status`` holds the code, ``.name`` its
    name."""

    def __init__(self, where: str, status: int):
        self.status = int(status)
        self.name = STATUS_NAMES.get(self.status, f"RFW_E_UNKNOWN({self.status})")
        super().__init__(f"{where} failed: {self.name} ({_STATUS_TEXT.get(self.name, 'unknown status')})")


def _check(status: int, where: str) -> None:
    if status != lib.RFW_OK:
        raise FirmwareError(where, status)


def version() -> int:
    """Firmware library version, (major << 16) | (minor << 8) | patch."""
    return int(lib.rfw_version())


# ---------------------------------------------------------------- table sets

_FIELD_SPEC = {name: (dt, shape) for name, dt, shape in FIELDS}
_DEFAULTS = {"version": TABLES_VERSION, "n_obs": N_OBS, "h1": H1, "h2": H2, "n_act": N_ACT}


def tables_checksum(arrays: Mapping[str, np.ndarray]) -> int:
    """CRC-32 (zlib) of every field before ``checksum``, in struct order, little-endian bytes."""
    return layout.tables_checksum(arrays)


@dataclass(frozen=True)
class Tables:
    """A table set (the fields of rfw_tables_t) as numpy arrays, e.g. built by the export at run time.

    ``Tables.from_arrays(fields)``: version and shapes default to the firmware's, the checksum to the
    CRC-32 of the contents (pass ``checksum=`` to store another value, e.g. to test refusal)."""

    arrays: Mapping[str, np.ndarray]

    @classmethod
    def from_arrays(cls, fields: Mapping[str, object], *, checksum: int | None = None) -> Tables:
        unknown = set(fields) - set(_FIELD_SPEC)
        if unknown:
            raise ValueError(f"unknown table fields: {sorted(unknown)}")
        arrays: dict[str, np.ndarray] = {}
        for name, dt, shape in FIELDS[:-1]:
            if name in fields:
                v = fields[name]
            elif name in _DEFAULTS:
                v = _DEFAULTS[name]
            else:
                raise ValueError(f"table field {name} is missing")
            a = np.asarray(v)
            if a.shape != shape:
                raise ValueError(f"table field {name}: shape {a.shape}, expected {shape}")
            if np.dtype(dt).kind in "iu":
                info = np.iinfo(np.dtype(dt))
                if a.dtype.kind not in "iub" or a.size and (a.min() < info.min or a.max() > info.max):
                    raise ValueError(f"table field {name}: values must be integers in {np.dtype(dt)} range")
            arrays[name] = np.array(a, dtype=np.dtype(dt).newbyteorder("="))
            arrays[name].setflags(write=False)
        if checksum is None:
            checksum = fields.get("checksum") if "checksum" in fields else tables_checksum(arrays)
        arrays["checksum"] = np.array(int(checksum) & 0xFFFFFFFF, dtype=np.uint32)
        return cls(arrays)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def replace(self, *, checksum: int | None = None, **fields) -> Tables:
        """A copy with some fields replaced (the checksum recomputed unless given)."""
        merged = {k: v for k, v in self.arrays.items() if k != "checksum"}
        merged.update(fields)
        return Tables.from_arrays(merged, checksum=checksum)

    def checksum(self) -> int:
        """The CRC-32 of the contents (not the stored field)."""
        return tables_checksum(self.arrays)

    def to_cdata(self):
        """A fresh ``rfw_tables_t *`` holding these tables (owned by the returned cdata)."""
        t = ffi.new("rfw_tables_t *")
        for name, _dt, shape in FIELDS:
            a = self.arrays[name]
            if shape == ():
                setattr(t, name, a.item())
            else:
                buf = np.ascontiguousarray(a)
                ffi.memmove(getattr(t, name), ffi.from_buffer(buf), buf.nbytes)
        return t

    def c_checksum(self) -> int:
        """The firmware's rfw_checksum() of these tables."""
        return int(lib.rfw_checksum(self.to_cdata()))


# ---------------------------------------------------------------- the relay


def _codes_cycle(codes, n: int):
    c = np.ascontiguousarray(codes, dtype=np.int16)
    if c.shape != (n, N_CH):
        raise ValueError(f"prefill codes: shape {c.shape}, expected ({n}, {N_CH})")
    return c


def _codes_sample(codes):
    c = np.ascontiguousarray(codes, dtype=np.int16)
    if c.shape != (N_CH,):
        raise ValueError(f"codes: shape {c.shape}, expected ({N_CH},)")
    return c


@dataclass(frozen=True)
class StepOutput:
    action: int  # the action the counter machine got (reset where supervised, countdown where interlocked)
    supervised: bool  # the overcurrent supervision held the relay (doc section 4a)
    interlocked: bool  # the reset interlock made the policy's reset a countdown (section 4a)
    held: bool  # the reset interlock holds (its pick-up after this sample, whatever the action)
    backstop: bool  # the step backstop fires (section 4a; whatever the action and the latch)
    declined: bool  # the decline reset made the action a reset (section 4a)
    kept: bool  # the monotone countdown made the policy's "set k" a countdown (section 4a)
    counter: int
    trip: bool
    tripped: bool
    q: np.ndarray  # float32 (11,): the Q-values (doc section 3b)
    obs: np.ndarray  # float32 (26,)


def _step_output(o) -> StepOutput:
    """An ``rfw_output_t`` as a StepOutput (arrays copied)."""
    return StepOutput(
        action=int(o.action), supervised=bool(o.supervised), interlocked=bool(o.interlocked),
        held=bool(o.held), backstop=bool(o.backstop), declined=bool(o.declined), kept=bool(o.kept),
        counter=int(o.counter), trip=bool(o.trip), tripped=bool(o.tripped),
        q=np.frombuffer(ffi.buffer(o.q), dtype=np.float32).copy(),
        obs=np.frombuffer(ffi.buffer(o.obs), dtype=np.float32).copy(),
    )


class Firmware:
    """One relay running the C firmware with a table set: ``prefill`` then ``step`` per sample."""

    def __init__(self, tables: Tables):
        self.tables = tables
        self._t = tables.to_cdata()
        self._st = ffi.new("rfw_state_t *")
        self._out = ffi.new("rfw_output_t *")
        self.samples_per_cycle = int(tables["samples_per_cycle"])
        _check(lib.rfw_init(self._st, self._t), "rfw_init (table set refused)")
        self.last: StepOutput | None = None

    def prefill(self, codes, n0: int = 0) -> None:
        """Start an episode with the pre-fault cycle ``codes`` (N, 6) int16 = samples n0-N .. n0-1 (the
        next step is sample n0; the trainer's convention, trainer/frontend.py); resets the counter machine."""
        n = self.samples_per_cycle
        c = _codes_cycle(codes, n)
        n0 = int(n0)
        _check(lib.rfw_prefill(self._st, self._t, ffi.cast("int16_t (*)[6]", ffi.from_buffer(c)), n, n0),
               "rfw_prefill")

    def step(self, codes, breaker_closed: bool) -> tuple[int, int, bool]:
        """One sample (6,) int16 -> (action, counter after the update, trip issued at this step).
        ``self.last`` holds the full output (q-values, observation)."""
        c = _codes_sample(codes)
        o = self._out
        _check(lib.rfw_step(self._st, self._t, ffi.cast("int16_t *", ffi.from_buffer(c)),
                            1 if breaker_closed else 0, o), "rfw_step")
        self.last = _step_output(o)
        return self.last.action, self.last.counter, self.last.trip

    @property
    def counter(self) -> int:
        return int(self._st.cm.counter)

    @property
    def tripped(self) -> bool:
        return bool(self._st.cm.tripped)

    @property
    def il_ref(self) -> np.float32:
        """The reset interlock's reference current (pu, section 4a)."""
        return np.float32(self._st.il_ref)

    @property
    def backstop_state(self) -> tuple[np.float32, bool, int]:
        """The step backstop's (reference current (pu), picked up, timer) (section 4a)."""
        st = self._st
        return np.float32(st.bs_ref), bool(st.bs_picked), int(st.bs_timer)

    def policy(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """The policy alone on observations (n, 26) float32 (or (26,)) -> (q float32 (n, 11), action (n,))."""
        return policy(self._t, obs)

    def frontend(self) -> FrontEnd:
        """A standalone front end with this table set's k_ch and samples_per_cycle."""
        return FrontEnd(self.tables["k_ch"], self.samples_per_cycle)

    def counter_machine(self) -> CounterMachine:
        """A standalone counter machine with this table set's tick."""
        return CounterMachine(int(self.tables["tick"]))


class RelayBlock:
    """A feeder's relays, each a ``Firmware`` (initialised and prefilled), stepped together over blocks
    of samples in C (``rfw_run``): ``run(codes, closed)`` steps every relay sample by sample and stops
    after the first sample at which any of them trips."""

    def __init__(self, firmwares):
        self.firmwares = list(firmwares)
        R = len(self.firmwares)
        if not 1 <= R <= lib.RFW_RUN_MAX_RELAYS:
            raise ValueError(f"RelayBlock: {R} relays, expected 1..{lib.RFW_RUN_MAX_RELAYS}")
        self.R = R
        self._st = ffi.new("rfw_state_t *[]", [f._st for f in self.firmwares])
        self._t = ffi.new("rfw_tables_t *[]", [f._t for f in self.firmwares])
        self._out = ffi.new("rfw_output_t[]", R)
        self._closed = np.ones(R, dtype=np.int32)
        self._n = ffi.new("uint32_t *")

    def run(self, codes, closed) -> int:
        """Samples ``codes`` int16 (K, R, 6) with the breaker inputs ``closed`` (R,) bool held over the
        block -> the number of samples run (K, or fewer where a relay tripped at the last one run)."""
        c = np.ascontiguousarray(codes, dtype=np.int16)
        if c.ndim != 3 or c.shape[1:] != (self.R, N_CH):
            raise ValueError(f"codes: shape {c.shape}, expected (K, {self.R}, {N_CH})")
        self._closed[:] = np.asarray(closed, dtype=bool)
        _check(lib.rfw_run(self._st, self._t, self.R, ffi.cast("int16_t *", ffi.from_buffer(c)), c.shape[0],
                           ffi.cast("int32_t *", ffi.from_buffer(self._closed)), self._out, self._n), "rfw_run")
        return int(self._n[0])

    def output(self, r: int) -> StepOutput:
        """Relay ``r``'s output of the last sample run."""
        return _step_output(self._out[r])

    def raw_output(self, r: int):
        """Relay ``r``'s ``rfw_output_t`` of the last sample run, uncopied: a view of the block's
        buffer, valid until the next ``run`` (its fields as StepOutput's, as C integers and arrays)."""
        return self._out[r]

    def trips(self) -> np.ndarray:
        """(R,) bool: the relays that issued a trip at the last sample run."""
        return np.array([bool(self._out[r].trip) for r in range(self.R)])


def policy(tables, obs) -> tuple[np.ndarray, np.ndarray]:
    """rfw_policy_batch: ``tables`` a Tables or an ``rfw_tables_t *``; obs (n, 26) or (26,) float32 ->
    (q float32 (n, 11) Q-values, actions int32 (n,)), or ((11,), scalar) for one observation.
    Validates version, shapes, zero points and in_scale, not the checksum (rfw_init does)."""
    t = tables.to_cdata() if isinstance(tables, Tables) else tables
    x = np.ascontiguousarray(obs, dtype=np.float32)
    single = x.ndim == 1
    x2 = x.reshape(1, -1) if single else x
    if x2.ndim != 2 or x2.shape[1] != N_OBS:
        raise ValueError(f"obs: shape {x.shape}, expected (n, {N_OBS})")
    n = x2.shape[0]
    q = np.empty((n, N_ACT), dtype=np.float32)
    a = np.empty(n, dtype=np.int32)
    if n:
        _check(lib.rfw_policy_batch(t, ffi.cast("float *", ffi.from_buffer(x2)), n,
                                    ffi.cast("float *", ffi.from_buffer(q, require_writable=True)),
                                    ffi.cast("int32_t *", ffi.from_buffer(a, require_writable=True))),
               "rfw_policy_batch")
    return (q[0], a[0]) if single else (q, a)


class FrontEnd:
    """The DFT front end on its own (rfw_frontend_*): prefill(codes (N, 6), n0) (samples n0-N .. n0-1)
    then step(codes (6,)) -> pu float32 (6,) for samples n0, n0 + 1, ..."""

    def __init__(self, k_ch, samples_per_cycle: int):
        self.k_ch = np.ascontiguousarray(k_ch, dtype=np.float64)
        if self.k_ch.shape != (N_CH,):
            raise ValueError(f"k_ch: shape {self.k_ch.shape}, expected ({N_CH},)")
        self._k = ffi.new("double[6]", self.k_ch.tolist())
        self.samples_per_cycle = int(samples_per_cycle)
        self._fe = ffi.new("rfw_frontend_t *")
        _check(lib.rfw_frontend_init(self._fe, self.samples_per_cycle), "rfw_frontend_init")
        self._pu = ffi.new("float[6]")

    def prefill(self, codes, n0: int = 0) -> np.ndarray:
        n = self.samples_per_cycle
        c = _codes_cycle(codes, n)
        n0 = int(n0)
        _check(lib.rfw_frontend_prefill(self._fe, self._k, ffi.cast("int16_t (*)[6]", ffi.from_buffer(c)),
                                        n, n0, self._pu), "rfw_frontend_prefill")
        return np.frombuffer(ffi.buffer(self._pu), dtype=np.float32).copy()

    def step(self, codes) -> np.ndarray:
        c = _codes_sample(codes)
        _check(lib.rfw_frontend_step(self._fe, self._k, ffi.cast("int16_t *", ffi.from_buffer(c)), self._pu),
               "rfw_frontend_step")
        return np.frombuffer(ffi.buffer(self._pu), dtype=np.float32).copy()

    @property
    def n(self) -> int:
        """Absolute number of the next sample."""
        return int(self._fe.n)


class CounterMachine:
    """The counter machine and trip latch on its own (rfw_counter_*)."""

    def __init__(self, tick: int = 1):
        if int(tick) < 1:
            raise ValueError("tick must be >= 1")
        self.tick = int(tick)
        self._c = ffi.new("rfw_counter_t *")
        self._trip = ffi.new("int *")
        _check(lib.rfw_counter_reset(self._c), "rfw_counter_reset")

    def step(self, action: int) -> bool:
        _check(lib.rfw_counter_step(self._c, self.tick, int(action), self._trip), "rfw_counter_step")
        return bool(self._trip[0])

    @property
    def state(self) -> tuple[int, bool, int, bool]:
        """(counter, active, phase, tripped)."""
        c = self._c
        return int(c.counter), bool(c.active), int(c.phase), bool(c.tripped)
