"""Firmware (C99) tests: build hygiene, table-set validation, and bit-exact agreement with independent
numpy / scalar Python statements of docs/relay_agent.md (the Q-network: section 3b)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import zlib

import numpy as np
import pytest

from firmware import rfw

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FW = os.path.join(ROOT, "firmware")


# ------------------------------------------------------------------ helpers


def random_tables(rng: np.random.Generator, *, spc: int = 16, tick: int = 1, ties: bool = False,
                  relu: bool = True, sup_pu: float = 0.0, il_pu: float = 0.0,
                  il_rel: float = 0.9, il_rise: float = 0.0, il_k: float = 0.0, il_v_hold: float = 0.0,
                  il_v_rise: float = 0.02, bs_pu: float = 0.0, bs_rise: float = 1.3, bs_drop: float = 1.15,
                  bs_k: float = 0.0, bs_delay: int = 1, dr_rel: float = 0.0, mc_on: int = 0) -> rfw.Tables:
    """A random but realistic table set (hidden outputs spread over the int8 range, Q-values over
    about +-40); supervision level ``sup_pu`` (0: off), reset interlock level ``il_pu`` (0: off),
    ratio ``il_rel``, rise ``il_rise`` (0: none needed), reference step ``il_k``, voltage hold
    ``il_v_hold`` (0: off) and its recovery ``il_v_rise``; step backstop level ``bs_pu`` (0: off),
    pick-up and drop-out rises ``bs_rise``, ``bs_drop``, reference step ``bs_k`` and delay ``bs_delay``
    (samples); decline reset ratio ``dr_rel`` (0: off); monotone countdown ``mc_on`` (0: off)."""
    k_ch = rng.uniform(0.3, 1.5, rfw.N_CH) * 2.0 / (spc * 16384 * 20000)  # ~1 pu at 20000 codes peak
    k_ch[rng.random(rfw.N_CH) < 0.2] = 0.0  # some absent channels
    f = {
        "samples_per_cycle": spc,
        "tick": tick,
        "k_ch": k_ch,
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
        "mc_on": int(mc_on),
        "obs_mean": rng.normal(0.5, 0.3, rfw.N_OBS).astype(np.float32),
        "obs_inv_std": rng.uniform(0.5, 4.0, rfw.N_OBS).astype(np.float32),
        "obs_clip": np.float32(2.5),  # random_obs reaches |xn| > 2.5 on ~10% of the features
        "in_scale": np.float32(rng.uniform(0.01, 0.05)),
        "in_zp": int(rng.integers(-20, 21)),
        "w1": rng.integers(-127, 128, (rfw.H1, rfw.N_OBS)),
        "b1": rng.integers(-20000, 20000, rfw.H1),
        "m1": rng.uniform(2e-4, 2e-3, rfw.H1).astype(np.float32),
        "zp1": -128 if relu else int(rng.integers(-128, 128)),
        "w2": rng.integers(-127, 128, (rfw.H2, rfw.H1)),
        "b2": rng.integers(-50000, 50000, rfw.H2),
        "m2": rng.uniform(5e-5, 5e-4, rfw.H2).astype(np.float32),
        "zp2": -128 if relu else int(rng.integers(-128, 128)),
        "w3": rng.integers(-127, 128, (rfw.N_ACT, rfw.H2)),
        "b3": rng.integers(-30000, 30000, rfw.N_ACT),
        "m3": rng.uniform(5e-5, 5e-4, rfw.N_ACT).astype(np.float32),
    }
    # multipliers that spread every layer's output over the int8 range on typical observations
    if not ties:
        pre = rfw.Tables.from_arrays(f)
        x = random_obs(rng, pre, 2000)
        for layer, target in (("1", 60.0), ("2", 60.0), ("3", 40.0)):
            t = rfw.Tables.from_arrays(f)
            acc = _ref_acc(t, x, layer)
            f["m" + layer] = (target / (acc.std(axis=0) + 1.0)).astype(np.float32)
    if ties:  # multipliers and scales that make exact .5 cases frequent (round half to even)
        f["in_scale"] = np.float32(0.5)
        f["obs_mean"] = np.zeros(rfw.N_OBS, np.float32)
        f["obs_inv_std"] = np.ones(rfw.N_OBS, np.float32)
        f["obs_clip"] = np.float32(60.0)  # observations k / 4, |k| < 400: some exactly at, some beyond
        f["m1"] = rng.choice(np.float32([0.5, 0.25, 0.125, 1 / 64]), rfw.H1).astype(np.float32)
        f["m2"] = rng.choice(np.float32([1 / 128, 1 / 256, 1 / 512]), rfw.H2).astype(np.float32)
        f["m3"] = rng.choice(np.float32([1 / 128, 1 / 256, 1 / 512]), rfw.N_ACT).astype(np.float32)
        f["w1"] = rng.integers(-3, 4, (rfw.H1, rfw.N_OBS))
        f["b1"] = rng.integers(-200, 200, rfw.H1)
    return rfw.Tables.from_arrays(f)


def _ref_acc(T: rfw.Tables, obs: np.ndarray, layer: str) -> np.ndarray:
    """int32 accumulators of one layer (for choosing test multipliers only)."""
    return ref_policy(T, obs, acc_of=layer)


def ref_policy(T: rfw.Tables, obs: np.ndarray, acc_of: str | None = None):
    """Independent numpy statement: normalization and clip (docs/relay_agent.md section 3a),
    QuantizeLinear, two QGemm layers with ORT's requantization (int32 acc with bias, float32
    multiplier, clamp in float, round half to even, add zp), the output layer in float (section 3b:
    q = float32(acc) * m3, no clamp, no rounding), argmax (first maximum)."""
    f32 = np.float32
    obs = np.asarray(obs, dtype=f32)
    xn = (obs - T["obs_mean"]) * T["obs_inv_std"]
    xn = np.clip(xn, -T["obs_clip"], T["obs_clip"])
    v = xn / T["in_scale"]
    q = np.clip(np.rint(v) + f32(T["in_zp"]), f32(-128), f32(127)).astype(np.int32)

    def layer(x, zp_in, w, b, m, zp_out):
        acc = (b.astype(np.int64) + (x.astype(np.int64) - int(zp_in)) @ w.astype(np.int64).T).astype(np.int32)
        y = acc.astype(f32) * m
        y = np.clip(y, f32(-128 - int(zp_out)), f32(127 - int(zp_out)))
        return (np.rint(y).astype(np.int32) + int(zp_out)).astype(np.int32)

    def acc_only(x, zp_in, w, b):
        return b.astype(np.int64) + (x.astype(np.int64) - int(zp_in)) @ w.astype(np.int64).T

    if acc_of == "1":
        return acc_only(q, T["in_zp"], T["w1"], T["b1"])
    h1 = layer(q, T["in_zp"], T["w1"], T["b1"], T["m1"], T["zp1"])
    if acc_of == "2":
        return acc_only(h1, T["zp1"], T["w2"], T["b2"])
    h2 = layer(h1, T["zp1"], T["w2"], T["b2"], T["m2"], T["zp2"])
    if acc_of == "3":
        return acc_only(h2, T["zp2"], T["w3"], T["b3"])
    acc3 = acc_only(h2, T["zp2"], T["w3"], T["b3"]).astype(np.int32)
    out = acc3.astype(f32) * T["m3"]
    assert out.dtype == f32
    return out, np.argmax(out, axis=-1)


class RefCounter:
    """docs/relay_agent.md section 4, scalar."""

    def __init__(self, tick: int):
        self.tick = tick
        self.counter, self.active, self.phase, self.tripped = 0, False, 0, False

    def step(self, a: int) -> bool:
        trip = False
        if self.tripped:
            pass
        elif a == 0:
            if self.active:
                self.phase = self.phase + 1
                if self.phase == self.tick:
                    self.phase = 0
                    self.counter = self.counter - 1
                    if self.counter == 0:
                        self.active = False
                        trip = True
                        self.tripped = True
        elif 1 <= a <= 9:
            self.counter, self.active, self.phase = a, True, 0
        elif a == 10:
            self.counter, self.active, self.phase = 0, False, 0
        else:
            raise ValueError("invalid action")
        return trip


class RefFrontEnd:
    """docs/relay_agent.md section 2 in numpy: int64 sums, float64 mul, mul, add, sqrt, float32 cast."""

    def __init__(self, k_ch, n: int):
        k = np.arange(n)
        self.C = np.round(16384 * np.cos(2 * np.pi * k / n)).astype(np.int64)
        self.S = np.round(16384 * np.sin(2 * np.pi * k / n)).astype(np.int64)
        self.k_ch = np.asarray(k_ch, dtype=np.float64)
        self.N = n
        self.ring = np.zeros((n, rfw.N_CH), dtype=np.int64)

    def _mag(self):
        re = (self.ring * self.C[:, None]).sum(axis=0)
        im = (self.ring * self.S[:, None]).sum(axis=0)
        dre, dim = re.astype(np.float64), im.astype(np.float64)
        mag = np.sqrt(dre * dre + dim * dim)
        return (mag * self.k_ch).astype(np.float32)

    def prefill(self, codes, n0):
        for j in range(self.N):  # samples n0 - N .. n0 - 1
            self.ring[(n0 - self.N + j) % self.N] = codes[j]
        return self._mag()

    def step(self, n, codes):
        self.ring[n % self.N] = codes
        return self._mag()


def random_obs(rng, T: rfw.Tables, n: int) -> np.ndarray:
    mean, std = T["obs_mean"], 1.0 / T["obs_inv_std"]
    obs = (mean + std * rng.normal(0, 1.5, (n, rfw.N_OBS))).astype(np.float32)
    obs[:, 24] = rng.integers(0, 2, n)
    obs[:, 25] = rng.integers(0, 10, n)
    return obs


# ------------------------------------------------------------------ build hygiene


@pytest.fixture(scope="module")
def static_lib(tmp_path_factory):
    build = tmp_path_factory.mktemp("rfwbuild")
    r = subprocess.run(["make", "-B", "-C", FW, f"BUILD={build}"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return build, r.stdout


def test_static_library_builds_with_werror(static_lib):
    build, log = static_lib
    assert (build / "librfw.a").is_file()
    compiles = [ln for ln in log.splitlines() if " -c " in ln]
    assert compiles
    for ln in compiles:
        for flag in ("-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-ffp-contract=off"):
            assert flag in ln.split(), (flag, ln)
        assert "fast-math" not in ln and "-Ofast" not in ln


def test_objects_no_heap_no_printf_no_mutable_globals(static_lib):
    build, _ = static_lib
    if shutil.which("nm") is None:
        pytest.skip("nm not available")
    objs = sorted(str(p) for p in build.glob("*.o"))
    out = subprocess.run(["nm", *objs], capture_output=True, text=True, check=True).stdout
    undefined = {ln.split()[-1] for ln in out.splitlines() if re.match(r"^\s+U ", ln)}
    forbidden = {"malloc", "calloc", "realloc", "free"}
    assert not undefined & forbidden, undefined & forbidden
    assert not [s for s in undefined if "printf" in s or s in ("puts", "putchar", "fputs")]
    # no writable data: only text and read-only symbols
    kinds = {ln.split()[-2] for ln in out.splitlines() if len(ln.split()) == 3}
    assert not kinds & set("DdBbCGgSs"), kinds
    # every external definition is rfw_-prefixed
    defined = [ln.split()[-1] for ln in out.splitlines() if len(ln.split()) == 3 and ln.split()[1].isupper()]
    assert defined and all(s.startswith("rfw_") for s in defined), defined


def test_field_list_matches_header():
    names = [name for name, _ in rfw.ffi.typeof("rfw_tables_t").fields]
    assert names == [f[0] for f in rfw.FIELDS]
    assert rfw.version() == 0x090000


def test_coefficient_table_is_current():
    gen = os.path.join(FW, "tools", "gen_coeffs.py")
    r = subprocess.run([os.sys.executable, gen], capture_output=True, text=True, check=True)
    with open(os.path.join(FW, "src", "rfw_coeffs.c"), encoding="utf-8") as f:
        assert f.read() == r.stdout


# ------------------------------------------------------------------ table-set validation


def test_checksum_matches_zlib():
    T = random_tables(np.random.default_rng(1))
    blob = b"".join(np.ascontiguousarray(T[name], dtype=dt).tobytes() for name, dt, _ in rfw.FIELDS[:-1])
    assert T.c_checksum() == zlib.crc32(blob) == int(T["checksum"])
    rfw.Firmware(T)  # accepted
    # the step backstop's fields, each its own value: in order, the delay as its uint32
    U = T.replace(bs_pu=np.float32(0.25), bs_rise=np.float32(1.5), bs_drop=np.float32(1.125), bs_k=np.float32(1 / 8),
                  bs_delay=0x01020304)
    assert U.c_checksum() == U.checksum() == int(U["checksum"]) != int(T["checksum"])


@pytest.mark.parametrize(
    "change,status",
    [
        (dict(version=1), "RFW_E_VERSION"),  # the layout before obs_clip
        (dict(version=2), "RFW_E_VERSION"),  # the layout with int8 Q-values (zp3, out_scale)
        (dict(version=3), "RFW_E_VERSION"),  # the layout before sup_pu
        (dict(version=4), "RFW_E_VERSION"),  # the layout before the reset interlock
        (dict(version=5), "RFW_E_VERSION"),  # the interlock's first layout (one ratio field)
        (dict(version=6), "RFW_E_VERSION"),  # the interlock without its rise (il_rise, il_k)
        (dict(version=7), "RFW_E_VERSION"),  # the interlock without its voltage hold (il_v_hold, il_v_rise)
        (dict(version=8), "RFW_E_VERSION"),  # before the step backstop (bs_pu, bs_rise, bs_drop, bs_k, bs_delay)
        (dict(version=9), "RFW_E_VERSION"),   # before the decline reset (dr_rel)
        (dict(version=10), "RFW_E_VERSION"),  # before the monotone countdown (mc_on)
        (dict(version=12), "RFW_E_VERSION"),
        (dict(n_obs=25), "RFW_E_SHAPE"),
        (dict(h1=127), "RFW_E_SHAPE"),
        (dict(samples_per_cycle=17), "RFW_E_SHAPE"),
        (dict(samples_per_cycle=128), "RFW_E_SHAPE"),
        (dict(tick=0), "RFW_E_PARAM"),
        (dict(zp2=300), "RFW_E_PARAM"),
        (dict(m3=np.full(11, np.inf, np.float32)), "RFW_E_PARAM"),
        (dict(m3=np.full(11, np.nan, np.float32)), "RFW_E_PARAM"),
        (dict(in_scale=np.float32(0)), "RFW_E_PARAM"),
        (dict(k_ch=np.full(6, np.nan)), "RFW_E_PARAM"),
        (dict(obs_clip=np.float32(0)), "RFW_E_PARAM"),
        (dict(obs_clip=np.float32(-0.0)), "RFW_E_PARAM"),
        (dict(obs_clip=np.float32(-24)), "RFW_E_PARAM"),
        (dict(obs_clip=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(obs_clip=np.float32(np.inf)), "RFW_E_PARAM"),
        (dict(sup_pu=np.float32(-0.5)), "RFW_E_PARAM"),
        (dict(sup_pu=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(sup_pu=np.float32(np.inf)), "RFW_E_PARAM"),
        (dict(il_pu=np.float32(-0.5)), "RFW_E_PARAM"),
        (dict(il_pu=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(il_rel=np.float32(0)), "RFW_E_PARAM"),
        (dict(il_rel=np.float32(1.5)), "RFW_E_PARAM"),
        (dict(il_rel=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(il_rise=np.float32(-0.5)), "RFW_E_PARAM"),
        (dict(il_rise=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(il_rise=np.float32(np.inf)), "RFW_E_PARAM"),
        (dict(il_k=np.float32(-0.01)), "RFW_E_PARAM"),
        (dict(il_k=np.float32(1.01)), "RFW_E_PARAM"),
        (dict(il_k=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(il_v_hold=np.float32(-0.5)), "RFW_E_PARAM"),
        (dict(il_v_hold=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(il_v_hold=np.float32(np.inf)), "RFW_E_PARAM"),
        (dict(il_v_rise=np.float32(-0.01)), "RFW_E_PARAM"),
        (dict(il_v_rise=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(bs_pu=np.float32(-0.5)), "RFW_E_PARAM"),
        (dict(bs_pu=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(bs_pu=np.float32(np.inf)), "RFW_E_PARAM"),
        (dict(bs_rise=np.float32(np.nan)), "RFW_E_PARAM"),           # off (bs_pu 0): still finite
        (dict(bs_drop=np.float32(np.inf)), "RFW_E_PARAM"),
        (dict(bs_k=np.float32(-0.01)), "RFW_E_PARAM"),
        (dict(bs_k=np.float32(1.01)), "RFW_E_PARAM"),
        (dict(bs_k=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(bs_pu=np.float32(0.1), bs_rise=np.float32(0)), "RFW_E_PARAM"),   # on: rise > 0 ...
        (dict(bs_pu=np.float32(0.1), bs_rise=np.float32(-1.3)), "RFW_E_PARAM"),
        (dict(bs_pu=np.float32(0.1), bs_drop=np.float32(0)), "RFW_E_PARAM"),   # ... 0 < drop <= rise ...
        (dict(bs_pu=np.float32(0.1), bs_drop=np.float32(-1)), "RFW_E_PARAM"),
        (dict(bs_pu=np.float32(0.1), bs_drop=np.float32(1.31)), "RFW_E_PARAM"),
        (dict(bs_pu=np.float32(0.1), bs_delay=0), "RFW_E_PARAM"),              # ... and a delay >= 1
        (dict(dr_rel=np.float32(-0.1)), "RFW_E_PARAM"), (dict(dr_rel=np.float32(1)), "RFW_E_PARAM"),
        (dict(dr_rel=np.float32(np.nan)), "RFW_E_PARAM"),
        (dict(mc_on=2), "RFW_E_PARAM"), (dict(mc_on=2**32 - 1), "RFW_E_PARAM"),
    ],
)
def test_init_refuses_bad_tables(change, status):
    T = random_tables(np.random.default_rng(2)).replace(**change)
    st = rfw.ffi.new("rfw_state_t *")
    assert rfw.STATUS_NAMES[rfw.lib.rfw_init(st, T.to_cdata())] == status
    assert st.magic == 0
    with pytest.raises(rfw.FirmwareError, match=status) as e:
        rfw.Firmware(T)
    assert "\n" not in str(e.value) and str(e.value).startswith("rfw_init")


@pytest.mark.parametrize("change", [
    dict(bs_rise=np.float32(0), bs_drop=np.float32(0), bs_delay=0),        # off: any rise, drop and delay
    dict(bs_rise=np.float32(-1), bs_drop=np.float32(2), bs_k=np.float32(1)),
    dict(bs_pu=np.float32(0.1), bs_rise=np.float32(1.2), bs_drop=np.float32(1.2), bs_delay=1),   # drop = rise
    dict(bs_pu=np.float32(0.1), bs_delay=2**32 - 1, bs_k=np.float32(0)),
])
def test_init_accepts_backstop_edges(change):
    rfw.Firmware(random_tables(np.random.default_rng(2)).replace(**change))


def test_init_refuses_corrupted_checksum():
    T = random_tables(np.random.default_rng(3))
    w2 = T["w2"].copy()
    w2[5, 7] ^= 1
    bad = T.replace(w2=w2, checksum=int(T["checksum"]))  # contents changed, old checksum kept
    st = rfw.ffi.new("rfw_state_t *")
    assert rfw.lib.rfw_init(st, bad.to_cdata()) == rfw.lib.RFW_E_CHECKSUM
    with pytest.raises(rfw.FirmwareError, match=r"RFW_E_CHECKSUM \(checksum does not match"):
        rfw.Firmware(bad)
    # corrupting the C struct in place is caught too
    t = T.to_cdata()
    t.b3[0] += 1
    assert rfw.lib.rfw_init(st, t) == rfw.lib.RFW_E_CHECKSUM
    assert rfw.lib.rfw_init(rfw.ffi.NULL, t) == rfw.lib.RFW_E_NULL
    assert rfw.lib.rfw_init(st, rfw.ffi.NULL) == rfw.lib.RFW_E_NULL


def test_state_errors():
    T = random_tables(np.random.default_rng(4))
    fw = rfw.Firmware(T)
    with pytest.raises(rfw.FirmwareError, match="RFW_E_STATE"):
        fw.step(np.zeros(6, np.int16), True)  # not prefilled
    with pytest.raises(ValueError):
        fw.prefill(np.zeros((8, 6), np.int16))
    other = random_tables(np.random.default_rng(5))
    fw.prefill(np.zeros((16, 6), np.int16))
    out = rfw.ffi.new("rfw_output_t *")
    codes = rfw.ffi.new("int16_t[6]")
    assert rfw.lib.rfw_step(fw._st, other.to_cdata(), codes, 1, out) == rfw.lib.RFW_E_STATE
    cm = rfw.CounterMachine(1)
    with pytest.raises(rfw.FirmwareError, match="RFW_E_ACTION"):
        cm.step(11)


# ------------------------------------------------------------------ bit-exact parity


@pytest.mark.parametrize("seed,kw", [(10, {}), (11, {"relu": False}), (12, {"ties": True})])
def test_policy_equals_numpy_reference(seed, kw):
    rng = np.random.default_rng(seed)
    T = random_tables(rng, **kw)
    obs = random_obs(rng, T, 10_000)
    if kw.get("ties"):
        obs[:, :24] = rng.integers(-400, 400, (10_000, 24)).astype(np.float32) * np.float32(0.25)
    obs[:50] = np.float32(1e30)  # saturation both ways
    obs[50:100] = np.float32(-1e30)
    q, a = rfw.policy(T, obs)
    q_ref, a_ref = ref_policy(T, obs)
    assert q.dtype == np.float32 and q.shape == (10_000, rfw.N_ACT)
    np.testing.assert_array_equal(q.view(np.uint32), q_ref.view(np.uint32))
    np.testing.assert_array_equal(a, a_ref)
    assert len(np.unique(q)) > 5000  # float Q-values, not a few int8 levels
    # single-observation entry point agrees
    qi = rfw.ffi.new("float[11]")
    ai = rfw.ffi.new("int *")
    ob = rfw.ffi.new("float[26]", obs[123].tolist())
    assert rfw.lib.rfw_policy(T.to_cdata(), ob, qi, ai) == 0
    one = np.frombuffer(rfw.ffi.buffer(qi), dtype=np.float32)
    assert np.array_equal(one.view(np.uint32), q[123].view(np.uint32)) and ai[0] == a[123]


def probe_tables(mean, inv_std, clip, in_scale, feats) -> rfw.Tables:
    """A network whose outputs are its quantized inputs: q[j] = float(x_q[feats[j]]) (j < len(feats))."""
    z = np.zeros
    w1, w2, w3 = z((rfw.H1, rfw.N_OBS), int), z((rfw.H2, rfw.H1), int), z((rfw.N_ACT, rfw.H2), int)
    for j, i in enumerate(feats):
        w1[j, i] = w2[j, j] = w3[j, j] = 1
    return rfw.Tables.from_arrays({
        "samples_per_cycle": 16, "tick": 1, "k_ch": z(rfw.N_CH), "sup_pu": np.float32(0),
        "il_pu": np.float32(0), "il_rel": np.float32(1), "il_rise": np.float32(0), "il_k": np.float32(0),
        "il_v_hold": np.float32(0), "il_v_rise": np.float32(0), "bs_pu": np.float32(0), "bs_rise": np.float32(0),
        "bs_drop": np.float32(0), "bs_k": np.float32(0), "bs_delay": 0, "dr_rel": np.float32(0),
        "mc_on": 0, "obs_mean": mean, "obs_inv_std": inv_std, "obs_clip": np.float32(clip),
        "in_scale": np.float32(in_scale), "in_zp": 0,
        "w1": w1, "b1": z(rfw.H1, int), "m1": np.ones(rfw.H1, np.float32), "zp1": 0,
        "w2": w2, "b2": z(rfw.H2, int), "m2": np.ones(rfw.H2, np.float32), "zp2": 0,
        "w3": w3, "b3": z(rfw.N_ACT, int), "m3": np.ones(rfw.N_ACT, np.float32),
    })


def c_quantized_input(mean, inv_std, clip, in_scale, obs) -> np.ndarray:
    """The firmware's int8 network input x_q (n, 26), read through probe networks."""
    out = np.empty((len(obs), rfw.N_OBS), np.int8)
    for lo in range(0, rfw.N_OBS, rfw.N_ACT):
        feats = list(range(lo, min(lo + rfw.N_ACT, rfw.N_OBS)))
        q, _ = rfw.policy(probe_tables(mean, inv_std, clip, in_scale, feats), obs)
        assert np.array_equal(q, np.rint(q))  # integers in [-128, 127], exact in float32
        out[:, feats] = q[:, : len(feats)].astype(np.int8)
    return out


def test_clip_bit_exact_numpy_c_trainer():
    """docs/relay_agent.md section 3a: xn = (obs - mean) * inv_std, then min(max(xn, -clip), clip), in
    float32: the trainer's ObsNormalizer.apply == export's numpy reference bit for bit, and the C
    firmware's quantized input == QuantizeLinear of that, with values beyond, at and next to +-clip."""
    networks = pytest.importorskip("trainer.networks")
    reference = pytest.importorskip("export.reference")
    f32 = np.float32
    rng = np.random.default_rng(50)
    clip = f32(2.75)
    mean = rng.normal(1.0, 0.5, rfw.N_OBS).astype(f32)
    inv_std = rng.uniform(0.5, 20.0, rfw.N_OBS).astype(f32)
    mean[:8], inv_std[:8] = 0.0, f32([1, 0.5, 2, 4, 1, 0.25, 1, 8])  # exact: xn = obs * 2^k
    n = 8000
    obs = (mean + rng.normal(0, 4.0, (n, rfw.N_OBS)) / inv_std).astype(f32)
    at = (clip / inv_std[:8]).astype(f32)  # xn exactly +-clip and the float32 neighbours
    obs[:1000, :8] = at * rng.choice(f32([-1, 1]), (1000, 8))
    obs[1000:1500, :8] = np.nextafter(at, f32(np.inf)) * rng.choice(f32([-1, 1]), (500, 8))
    obs[1500:2000, :8] = np.nextafter(at, f32(0)) * rng.choice(f32([-1, 1]), (500, 8))
    obs[2000:2100] = f32(1e30)
    obs[2100:2200] = f32(-1e30)
    obs[2200:2300] = f32(np.inf)
    obs[2300:2400] = f32(-np.inf)
    obs[2400:2500] = rng.uniform(-300, 300, (100, rfw.N_OBS)).astype(f32)  # fault-sized

    nz = networks.ObsNormalizer(mean, inv_std, clip)
    assert nz.clip.dtype == np.float32 and nz.clip == clip
    xn_tr = nz.apply(obs)
    xn_ref = reference.normalize_obs(obs, mean, inv_std, clip)
    raw = (obs - mean) * inv_std
    statement = np.clip(raw, -clip, clip)  # float32 scalars: the doc's numpy statement
    assert xn_tr.dtype == xn_ref.dtype == statement.dtype == np.float32
    np.testing.assert_array_equal(xn_tr.view(np.uint32), xn_ref.view(np.uint32))
    np.testing.assert_array_equal(xn_tr.view(np.uint32), statement.view(np.uint32))
    assert np.abs(xn_tr).max() == clip
    assert (np.abs(raw) == clip).sum() > 1000 and (np.abs(raw) > clip).sum() > 5000
    assert ((np.abs(raw) < clip) & (np.abs(raw) > clip * f32(0.999))).any()
    # without a clip (inf) the trainer and reference are the plain affine map
    np.testing.assert_array_equal(networks.ObsNormalizer(mean, inv_std).apply(obs[2400:]), raw[2400:])

    in_scale = f32(clip / f32(100))  # +-clip -> codes +-100: the clip is visible, not int8 saturation
    x_q = np.clip(np.rint(xn_ref / in_scale), f32(-128), f32(127)).astype(np.int8)
    c_q = c_quantized_input(mean, inv_std, clip, in_scale, obs)
    np.testing.assert_array_equal(c_q, x_q)
    assert np.abs(c_q.astype(int)).max() == 100 and (np.abs(c_q.astype(int)) == 100).sum() > 5000
    # and the full policy on probe tables agrees with the independent statement of the MLP
    T = probe_tables(mean, inv_std, clip, in_scale, range(11))
    np.testing.assert_array_equal(rfw.policy(T, obs)[0], ref_policy(T, obs)[0])
    # no clip (FLT_MAX in the tables): the same values saturate the int8 input instead
    big = np.finfo(f32).max
    c_noclip = c_quantized_input(mean, inv_std, big, in_scale, obs)
    x_noclip = np.clip(np.rint(reference.normalize_obs(obs, mean, inv_std) / in_scale), -128, 127)
    np.testing.assert_array_equal(c_noclip, x_noclip.astype(np.int8))
    assert (c_noclip == 127).sum() > 1000


def test_policy_entry_points_refuse_bad_clip():
    T = random_tables(np.random.default_rng(51))
    obs = random_obs(np.random.default_rng(52), T, 4)
    for bad in (0.0, -1.0, np.nan, np.inf):
        t = T.replace(obs_clip=np.float32(bad))
        with pytest.raises(rfw.FirmwareError, match="RFW_E_PARAM"):
            rfw.policy(t, obs)
        qi, ai = rfw.ffi.new("float[11]"), rfw.ffi.new("int *")
        ob = rfw.ffi.new("float[26]", obs[0].tolist())
        assert rfw.lib.rfw_policy(t.to_cdata(), ob, qi, ai) == rfw.lib.RFW_E_PARAM


@pytest.mark.parametrize("in_zp,zp", [(-128, -128), (127, 127), (-128, 127), (127, -128), (5, -7)])
def test_policy_extreme_weights_and_zero_points(in_zp, zp):
    """Weights at -128 / 127, zero points at the int8 ends, saturated inputs: the accumulator bounds of
    the firmware's dot products (w + 128 trick, int32 sums) and the rounding stay exact."""
    rng = np.random.default_rng([60, in_zp + 128, zp + 128])
    T = random_tables(rng, relu=False)

    def ext(shape):
        return rng.choice(np.array([-128, 127, -127, 0, 1, -1]), shape, p=[.35, .35, .1, .1, .05, .05])

    T = T.replace(w1=ext((rfw.H1, rfw.N_OBS)), w2=ext((rfw.H2, rfw.H1)), w3=ext((rfw.N_ACT, rfw.H2)),
                  in_zp=in_zp, zp1=zp, zp2=zp, obs_clip=np.float32(1e30))
    obs = random_obs(rng, T, 3000)
    for layer in "123":  # spread the hidden layers' outputs over the int8 range (some saturate)
        acc = _ref_acc(T, obs, layer)
        T = T.replace(**{"m" + layer: (80.0 / (acc.std(axis=0) + 1.0)).astype(np.float32)})
    obs[:1000] = rng.choice(np.float32([-1e30, 1e30]), (1000, rfw.N_OBS))
    q, a = rfw.policy(T, obs)
    q_ref, a_ref = ref_policy(T, obs)
    np.testing.assert_array_equal(q.view(np.uint32), q_ref.view(np.uint32))
    np.testing.assert_array_equal(a, a_ref)
    assert len(np.unique(q)) > 20


def test_float_output_and_first_maximum():
    """Section 3b: q[n] = (float)acc[n] * m3[n] with no clamp and no rounding (accumulators far beyond
    an int8 range, multipliers that are not powers of two), and the action is the first index of the
    maximum when Q-values tie exactly."""
    rng = np.random.default_rng(70)
    T = random_tables(rng)
    z = np.zeros
    b3 = np.array([5, -7, 1_000_000, -2_000_000_000, 2_000_000_000, 3, 2_000_000_000, 9, 9, 0, 2_000_000_000])
    m3 = np.float32([0.1, 0.3, 1e-3, 7e-7, 1.1e-9, 3.3, 1.1e-9, 0.5, 0.5, 1.0, 1.1e-9])
    T = T.replace(w3=z((rfw.N_ACT, rfw.H2), int), b3=b3, m3=m3)
    obs = random_obs(rng, T, 5)
    q, a = rfw.policy(T, obs)
    want = b3.astype(np.int32).astype(np.float32) * m3  # float32 product of the exact accumulator
    assert np.array_equal(q, np.tile(want, (5, 1)))
    assert np.array_equal(q.view(np.uint32), np.tile(want.view(np.uint32), (5, 1)))
    assert np.abs(want).max() > 1000 and np.all(a == 2)  # far outside what an int8 output could hold
    # 4, 6 and 10 tie exactly (2.2): with the rest lowered, the first of them wins
    lowered = b3.copy()
    lowered[[2, 5, 7, 8]] = 0
    q, a = rfw.policy(T.replace(b3=lowered), obs)
    assert q[0, 4] == q[0, 6] == q[0, 10] == q[0].max() and np.all(a == 4)
    # two equal maxima (7 and 8): the first, in the policy and in rfw_step
    b3c = np.zeros(rfw.N_ACT, np.int64)
    b3c[[7, 8]] = 9
    tied = T.replace(b3=b3c, m3=np.full(rfw.N_ACT, 0.5, np.float32))
    q, a = rfw.policy(tied, obs)
    assert np.all(a == 7) and np.all(q[:, 7] == q[:, 8]) and np.all(q[:, 7] == np.float32(4.5))
    assert run_composed(tied, rfw.Firmware(tied), waveform_codes(rng, 16, 8), open_at=8) == ([7] * 8, 0, 0)


@pytest.mark.parametrize("tick", [1, 2, 5])
def test_counter_machine_equals_doc(tick):
    rng = np.random.default_rng(20 + tick)
    p = np.full(11, 0.02)  # mostly countdowns so counters run out; some sets and resets
    p[0], p[10] = 0.75, 0.07
    p /= p.sum()
    for _episode in range(200):
        cm, ref = rfw.CounterMachine(tick), RefCounter(tick)
        for a in rng.choice(11, size=int(rng.integers(5, 80)), p=p):
            assert cm.step(int(a)) == ref.step(int(a))
            assert cm.state == (ref.counter, ref.active, ref.phase, ref.tripped)
    # latched: any action, even an invalid one, is ignored once tripped (section 4 order)
    cm = rfw.CounterMachine(1)
    cm.step(1)
    assert cm.step(0) is True
    assert cm.step(11) is False and cm.step(0) is False and cm.state == (0, False, 0, True)


@pytest.mark.parametrize("spc", rfw.SUPPORTED_SPC)
def test_frontend_equals_numpy(spc):
    rng = np.random.default_rng(spc)
    k_ch = rng.uniform(1e-10, 1e-6, 6)
    k_ch[2] = 0.0
    for n0 in (0, 7, -1000003):
        fe, ref = rfw.FrontEnd(k_ch, spc), RefFrontEnd(k_ch, spc)
        pre = rng.integers(-32768, 32768, (spc, 6)).astype(np.int16)
        np.testing.assert_array_equal(fe.prefill(pre, n0), ref.prefill(pre, n0))
        codes = rng.integers(-32768, 32768, (300, 6)).astype(np.int16)
        codes[:40] = rng.choice(np.int16([-32768, 32767]), (40, 6))  # full scale
        for j, c in enumerate(codes):
            pu = fe.step(c)
            assert pu.dtype == np.float32
            np.testing.assert_array_equal(pu, ref.step(n0 + j, c))
        assert fe.n == n0 + len(codes)
    assert np.all(pu[2] == 0)


def waveform_codes(rng, spc: int, t_len: int, step_at: int = 100) -> np.ndarray:
    """(spc + t_len, 6) int16: prefill cycle then t_len samples, amplitude x3 from step_at on."""
    t = np.arange(-spc, t_len)
    base = np.sin(2 * np.pi * (t / spc)[:, None] + np.arange(6))
    amp = rng.uniform(2000, 30000, 6) * (1 + 2 * (t > step_at))[:, None]
    noisy = np.rint(base * amp + rng.normal(0, 50, base.shape))
    return np.clip(noisy, -32768, 32767).astype(np.int16)


def run_composed(T: rfw.Tables, fw: rfw.Firmware, codes: np.ndarray, open_at: int) -> tuple[list[int], int, int]:
    """Run fw over codes and check every step against numpy front end + observation (section 3) +
    numpy policy + supervision, reset interlock and step backstop (section 4a, written out) + doc
    counter machine and the backstop's trip of a relay not tripped before. Returns the actions and
    the numbers of supervised and of interlocked steps."""
    spc, tick = int(T["samples_per_cycle"]), int(T["tick"])
    fw.prefill(codes[:spc])
    fe, cm = RefFrontEnd(T["k_ch"], spc), RefCounter(tick)
    hist = [fe.prefill(codes[:spc], 0)] * 4
    ref, picked = max(hist[0][0], hist[0][1], hist[0][2]), False   # the interlock's reference, pick-up
    bs_ref, bs_picked, bs_timer = ref, False, 0                     # the backstop's reference, pick-up, timer
    bs_delay = int(T["bs_delay"])
    actions, trips, held, sealed = [], 0, 0, 0
    for n in range(len(codes) - spc):
        breaker = n < open_at
        pu = fe.step(n, codes[spc + n])
        hist = hist[1:] + [pu]
        remaining = np.float32(cm.counter) - np.float32(cm.phase) / np.float32(tick)   # section 3
        obs = np.concatenate(hist + [np.float32([1.0 if breaker else 0.0, remaining])])
        q_ref, a_ref = ref_policy(T, obs[None])
        supervised = bool(max(pu[0], pu[1], pu[2]) < T["sup_pu"])
        i_now, i_old = max(pu[0], pu[1], pu[2]), max(hist[0][0], hist[0][1], hist[0][2])   # float32
        v_present = [v for v in pu[3:] if v > 0]
        released = (T["il_v_hold"] == 0 or not v_present or min(v_present) >= T["il_v_hold"]
                    or any(np.float32(pu[c] - hist[0][c]) > T["il_v_rise"] for c in range(3, 6)))
        falling = i_now < T["il_rel"] * i_old and released
        picked = bool(T["il_pu"] > 0 and i_now >= T["il_pu"] and not falling
                      and (picked or i_now >= T["il_rise"] * ref))
        if not picked:
            ref = np.float32(ref + np.float32(T["il_k"] * np.float32(i_now - ref)))
        bs_level = T["bs_drop"] if bs_picked else T["bs_rise"]
        bs_picked = bool(T["bs_pu"] > 0 and i_now >= T["bs_pu"] and i_now >= np.float32(bs_level * bs_ref))
        bs_timer = min(bs_timer + 1, bs_delay) if bs_picked else 0
        if not bs_picked:
            bs_ref = np.float32(bs_ref + np.float32(T["bs_k"] * np.float32(i_now - bs_ref)))
        fires = bs_picked and bs_timer >= bs_delay
        a_pol = int(a_ref[0])
        kept = bool(T["mc_on"] and cm.active and 1 <= a_pol <= 9               # the monotone countdown (4a)
                    and a_pol * tick >= cm.counter * tick - cm.phase)
        a_pol = 0 if kept else a_pol
        declined = bool(cm.active and i_now < np.float32(T["dr_rel"] * i_old))   # the decline reset (4a)
        a_pol = 10 if declined else a_pol
        interlocked = bool(not supervised and picked and a_pol == 10)
        a_exec = 10 if supervised else 0 if interlocked else a_pol
        was_tripped = cm.tripped
        trip_ref = cm.step(a_exec)
        if fires and not was_tripped:   # the backstop's trip: the latch only
            cm.tripped = trip_ref = True
        action, counter, trip = fw.step(codes[spc + n], breaker)
        np.testing.assert_array_equal(fw.last.obs, obs.astype(np.float32))
        assert fw.last.q.dtype == np.float32
        np.testing.assert_array_equal(fw.last.q.view(np.uint32), q_ref[0].view(np.uint32))
        assert (action, counter, trip, fw.last.tripped) == (a_exec, cm.counter, trip_ref, cm.tripped)
        assert (fw.last.supervised, fw.last.interlocked, fw.last.held) == (supervised, interlocked, picked)
        assert fw.last.backstop == fires and fw.backstop_state == (bs_ref, bs_picked, bs_timer)
        assert fw.last.declined == declined and fw.last.kept == kept
        actions.append(action)
        trips += trip
        held += supervised
        sealed += interlocked
    assert trips <= 1
    return actions, held, sealed


def test_step_equals_composed_reference():
    """rfw_step == numpy front end + observation + numpy policy + supervision + reset interlock + doc
    counter machine, random tables, the supervision off and at a level the waveforms cross, each with
    the reset interlock off, on above the level, on alone and on below it (the supervision first),
    with and without its rise, with and without the monotone countdown (``test_step_interlock_path``
    drives the interlock itself)."""
    rng = np.random.default_rng(30)
    seen, held, steps = set(), 0, 0
    for i, (tick, spc, sup_pu, il_pu, il_rise) in enumerate((
            (1, 16, 0.0, 0.0, 0.0), (3, 12, 0.0, 2.0, 0.0), (1, 16, 2.5, 0.0, 0.0), (3, 12, 2.5, 0.0, 0.0),
            (1, 16, 2.5, 3.0, 0.0), (3, 12, 2.5, 2.0, 0.0), (1, 16, 0.0, 2.0, 1.3), (3, 12, 2.5, 3.0, 1.5))):
        T = random_tables(rng, spc=spc, tick=tick, sup_pu=sup_pu, il_pu=il_pu, il_rise=il_rise, il_k=1 / (4 * spc),
                          mc_on=i % 2)   # every other one with the monotone countdown
        # centre the output layer so that several actions compete
        acc = _ref_acc(T, random_obs(rng, T, 2000), "3")
        bonus = np.zeros(rfw.N_ACT)
        bonus[[0, 1, 2]] = 1.0, 0.6, 0.3
        b3 = T["b3"] - acc.mean(axis=0) + bonus * acc.std(axis=0)
        T = T.replace(b3=np.rint(b3).astype(np.int64))
        fw = rfw.Firmware(T)
        for _episode in range(3):
            actions, h, _ = run_composed(T, fw, waveform_codes(rng, spc, 400), open_at=300)
            seen.update(actions)
            held, steps = held + h, steps + len(actions)
    assert len(seen) >= 3 and 0 < held < steps / 2


@pytest.mark.parametrize("tick", [1, 4])
@pytest.mark.parametrize("sup_pu", [0.0, 1e6])
def test_step_trip_path(tick, sup_pu):
    """A hand-built network: 'set 1' while the counter is 0, countdown otherwise -> trips, latch;
    under a supervision level above every current: reset at every step, never a trip."""
    rng = np.random.default_rng(40)
    T = random_tables(rng, tick=tick, sup_pu=sup_pu)
    z = np.zeros
    w1, w2, w3 = z((rfw.H1, rfw.N_OBS), int), z((rfw.H2, rfw.H1), int), z((rfw.N_ACT, rfw.H2), int)
    w1[0, 25] = w2[0, 0] = w3[0, 0] = 1  # q[0] = 16 * counter
    b3 = np.full(rfw.N_ACT, -100)
    b3[0], b3[1] = 0, 2  # counter 0 -> action 1 (set 1), counter 0.25..1 -> action 0 (countdown)
    T = T.replace(
        obs_mean=z(26, np.float32), obs_inv_std=np.ones(26, np.float32), obs_clip=np.float32(24),
        in_scale=np.float32(1 / 16), in_zp=0,
        w1=w1, b1=z(rfw.H1, int), m1=np.ones(rfw.H1, np.float32), zp1=-128,
        w2=w2, b2=z(rfw.H2, int), m2=np.ones(rfw.H2, np.float32), zp2=-128,
        w3=w3, b3=b3, m3=np.ones(rfw.N_ACT, np.float32),
    )
    fw = rfw.Firmware(T)
    for _episode in range(2):  # prefill starts a new episode (counter machine reset)
        actions, held, _ = run_composed(T, fw, waveform_codes(rng, 16, 20), open_at=20)
        if sup_pu:
            assert actions == [10] * 20 and held == 20 and not fw.tripped
            continue
        assert actions[:2] == [1, 0] and fw.tripped
        assert actions[1 + tick:] == [1] * (len(actions) - 1 - tick)  # latched: counter stays 0


def arm_reset_tables(rng: np.random.Generator, **kw) -> rfw.Tables:
    """``random_tables(rng, **kw)`` with a hand-built network: 'set 3' while the counter is 0, reset
    once armed."""
    T = random_tables(rng, **kw)
    z = np.zeros
    w1, w2, w3 = z((rfw.H1, rfw.N_OBS), int), z((rfw.H2, rfw.H1), int), z((rfw.N_ACT, rfw.H2), int)
    w1[0, 25] = w2[0, 0] = w3[10, 0] = 1  # q[10] = 16 * counter
    b3 = np.full(rfw.N_ACT, -100)
    b3[3], b3[10] = 2, 0  # counter 0 -> action 3 (set 3), counter 0.25..3 -> action 10 (reset)
    return T.replace(
        obs_mean=z(26, np.float32), obs_inv_std=np.ones(26, np.float32), obs_clip=np.float32(24),
        in_scale=np.float32(1 / 16), in_zp=0,
        w1=w1, b1=z(rfw.H1, int), m1=np.ones(rfw.H1, np.float32), zp1=-128,
        w2=w2, b2=z(rfw.H2, int), m2=np.ones(rfw.H2, np.float32), zp2=-128,
        w3=w3, b3=b3, m3=np.ones(rfw.N_ACT, np.float32),
    )


@pytest.mark.parametrize("tick", [1, 4])
@pytest.mark.parametrize("sup_pu,il_pu", [(0.0, 1e-6), (1e-6, 1e-6), (0.0, 0.0), (0.0, 1e6), (1e6, 1e-6)])
def test_step_interlock_path(tick, sup_pu, il_pu):
    """``arm_reset_tables``: with the reset interlock, every current above its level and none falling
    (the waveform is steady before its step), each reset is a countdown: the relay trips 3 counter
    units after arming. Without it, or with its level above every current, it arms and resets for
    ever; under a supervision level above every current the supervision resets it at every step (the
    supervision first). (``test_step_interlock_rise`` adds the rise.)"""
    rng = np.random.default_rng(41)
    T = arm_reset_tables(rng, tick=tick, sup_pu=sup_pu, il_pu=il_pu)
    fw = rfw.Firmware(T)
    steps = 3 * tick + 6
    actions, held, sealed = run_composed(T, fw, waveform_codes(rng, 16, steps), open_at=steps)
    if sup_pu == 1e6:
        assert actions == [10] * steps and held == steps and sealed == 0 and not fw.tripped
    elif il_pu == 1e-6:
        assert actions[:1 + 3 * tick] == [3] + [0] * 3 * tick and sealed == 3 * tick and fw.tripped
    else:
        assert actions == ([3, 10] * steps)[:steps] and held == sealed == 0 and not fw.tripped


@pytest.mark.parametrize("tick", [1, 4])
def test_step_interlock_rise(tick):
    """``arm_reset_tables`` with the reset interlock's rise (1.5 times the reference): on the steady
    waveform before its step no rise is seen, so the relay arms and resets; within a cycle of the step
    (amplitude x3) the interlock picks up and the relay trips 3 counter units after its last arming."""
    rng = np.random.default_rng(42)
    T = arm_reset_tables(rng, tick=tick, il_pu=1e-6, il_rise=1.5, il_k=1 / 64)
    fw = rfw.Firmware(T)
    steps, step_at = 100 + 3 * tick + 20, 100
    actions, _, sealed = run_composed(T, fw, waveform_codes(rng, 16, steps, step_at), open_at=steps)
    i0 = actions.index(0)   # the first reset the interlock refused
    assert step_at < i0 < step_at + 16 and actions[:i0] == ([3, 10] * steps)[:i0] and actions[i0 - 1] == 3
    assert actions[i0:i0 + 3 * tick] == [0] * (3 * tick) and sealed == 3 * tick and fw.tripped


def fall_codes(rng, spc: int, t_len: int, recover: bool) -> np.ndarray:
    """(spc + t_len, 6) int16: a fault from sample 100 to 200 (currents x3, voltages halved), then
    the currents back and the voltages back too where ``recover`` (a clearing), else held down (the
    fault's DC-offset swing, in the simplest form: a fall of the current under a held voltage)."""
    t = np.arange(-spc, t_len)
    base = np.sin(2 * np.pi * (t / spc)[:, None] + np.arange(6))
    fault = (t > 100) & (t <= 200)
    held = fault | ((t > 200) & (not recover))
    amp = np.empty((len(t), 6))
    amp[:, :3] = 6000 * (1 + 2 * fault)[:, None]
    amp[:, 3:] = 16000 * np.where(held, 0.5, 1.0)[:, None]
    return np.clip(np.rint(base * amp + rng.normal(0, 50, base.shape)), -32768, 32767).astype(np.int16)


def trainer_parts():
    """The trainer's relay parts (front end, observation, counter machine, relay rules) as one namespace."""
    import types

    mods = [pytest.importorskip(f"trainer.{m}") for m in ("frontend", "observation", "counter", "relay_rules")]
    return types.SimpleNamespace(**{k: v for m in mods for k, v in vars(m).items() if not k.startswith("_")})


def trainer_relay(relay, T: rfw.Tables, codes: np.ndarray):
    """The firmware and ``relay`` (the trainer's) FrontEnd, History, CounterMachine, ResetInterlock
    and StepBackstop of one relay with the tables ``T``, each prefilled with the first cycle of
    ``codes``."""
    spc = int(T["samples_per_cycle"])
    fw = rfw.Firmware(T)
    fw.prefill(codes[:spc], 0)
    front, hist, cm = relay.FrontEnd(T["k_ch"], spc), relay.History(1), relay.CounterMachine(1, int(T["tick"]))
    hist.prefill(front.prefill(codes[None, :spc], 0))
    lock = relay.ResetInterlock(1, T["il_pu"], T["il_rel"], T["il_rise"], T["il_k"], T["il_v_hold"], T["il_v_rise"])
    lock.prefill(hist.values[:, -1])
    bs = relay.StepBackstop(1, T["bs_pu"], T["bs_rise"], T["bs_drop"], T["bs_k"], T["bs_delay"])
    bs.prefill(hist.values[:, -1])
    return fw, front, hist, cm, lock, bs


def trainer_steps(relay, T: rfw.Tables, codes: np.ndarray, steps: int):
    """The firmware and ``relay`` (the trainer's) relay of ``trainer_relay`` stepped side by side over
    ``steps`` samples of ``codes``, the breaker closed: the policy's action through the monotone
    countdown, the decline reset and the supervision with the reset interlock (section 4a, in the
    simulator's order), then the counter machine. Asserts they agree on the action, the counter and
    the trip at every step; yields the firmware's ``StepOutput`` of each."""
    fw, front, hist, cm, lock, _bs = trainer_relay(relay, T, codes)
    spc = int(T["samples_per_cycle"])
    for n in range(steps):
        mag = front.step(n, codes[None, spc + n])
        hist.push(mag)
        obs = relay.build_observation(hist, np.array([True]), cm.remaining())
        _q, a = rfw.policy(T, obs)
        a = relay.monotone_countdown(a, cm.counter, cm.phase, cm.active, cm.tick, bool(T["mc_on"]))
        a = relay.decline_reset(a, mag, hist.values[:, 0], cm.active, T["dr_rel"])
        a = relay.supervise(a, mag, T["sup_pu"], held=lock.step(mag, hist.values[:, 0]))
        trip = cm.step(a)
        action, counter, fw_trip = fw.step(codes[spc + n], True)
        assert (action, counter, fw_trip) == (int(a[0]), int(cm.counter[0]), bool(trip[0]))
        yield fw.last


def test_step_interlock_voltage_hold():
    """The reset interlock's voltage hold (``il_v_hold``): a fall of the current under a voltage held
    below it and not recovering is no clearing, so the pick-up outlasts it; a fall with the voltage
    recovering (by more than ``il_v_rise``) releases it, as does any fall with the hold off. C ==
    the written-out reference (``run_composed``) == trainer.relay_rules.ResetInterlock at every step."""
    relay = trainer_parts()
    rng = np.random.default_rng(43)
    spc, steps = 16, 260
    k_ch = np.full(rfw.N_CH, 2.0 / (spc * 16384 * 20000))   # voltages about 0.8 pu, 0.4 under the fault
    ends = {}
    for v_hold in (0.0, 0.9):
        T = random_tables(rng, spc=spc, il_pu=1e-6, il_rise=1.3, il_k=1 / 64, il_v_hold=v_hold).replace(k_ch=k_ch)
        for recover in (False, True):
            codes = fall_codes(rng, spc, steps, recover)
            run_composed(T, rfw.Firmware(T), codes, open_at=steps)
            fw, front, hist, _cm, lock, _bs = trainer_relay(relay, T, codes)
            held = []
            for n in range(steps):
                mag = front.step(n, codes[None, spc + n])
                hist.push(mag)
                up = lock.step(mag, hist.values[:, 0])
                fw.step(codes[spc + n], True)
                assert fw.last.held == bool(up[0])
                held.append(bool(up[0]))
            assert not any(held[:100]) and all(held[118:200])   # picked up on the fault's rise
            ends[v_hold, recover] = held[-1]
    assert ends == {(0.0, False): False, (0.0, True): False, (0.9, False): True, (0.9, True): False}


def step_codes(rng, spc: int, t_len: int) -> np.ndarray:
    """(spc + t_len, 6) int16: load, the currents up 1.5 times over samples 100 .. 129 (shorter than a
    40-sample delay: a downstream clearing), back to load, then up 1.5 times again from sample 200 on."""
    t = np.arange(-spc, t_len)
    base = np.sin(2 * np.pi * (t / spc)[:, None] + np.arange(6))
    up = ((t >= 100) & (t < 130)) | (t >= 200)
    amp = np.tile(rng.uniform(4000, 12000, 6), (len(t), 1))   # about 0.2 .. 0.6 pu at the tests' k_ch
    amp[:, :3] *= np.where(up, 1.5, 1.0)[:, None]
    return np.clip(np.rint(base * amp + rng.normal(0, 50, base.shape)), -32768, 32767).astype(np.int16)


def reset_tables(rng: np.random.Generator, **kw) -> rfw.Tables:
    """``random_tables(rng, **kw)`` whose network chooses reset (10) at every step: no counter trip."""
    b3 = np.full(rfw.N_ACT, -100)
    b3[10] = 100
    return random_tables(rng, **kw).replace(w3=np.zeros((rfw.N_ACT, rfw.H2), int), b3=b3)


BACKSTOP = dict(bs_rise=1.3, bs_drop=1.15, bs_k=1 / 64, bs_delay=40)


@pytest.mark.parametrize("net,bs_pu", [("reset", 0.1), ("reset", 1e6), ("random", 0.1), ("arm_reset", 0.1)])
def test_step_backstop_equals_trainer(net, bs_pu):
    """The step backstop (section 4a): on a step of the currents that drops out before its 40-sample
    delay nothing fires; on one that lasts, it fires 40 samples after its pick-up and trips the relay
    once (the latch only), and fires on while picked up; with its level above every current it never
    picks up. C == the written-out reference (``run_composed``) == trainer.relay_rules.StepBackstop +
    ResetInterlock, supervise and CounterMachine + the simulator's latch rule (``FeederSim.step``: a
    relay not tripped before the step) at every step, the float32 reference bit for bit. Networks:
    reset at every step (the backstop's trip the only one), random, and ``arm_reset_tables`` under the
    reset interlock (its counter trips first: the backstop fires later and issues no trip)."""
    relay = trainer_parts()
    rng = np.random.default_rng(44)
    spc, tick, steps = 16, 2, 300
    k_ch = np.full(rfw.N_CH, 2.0 / (spc * 16384 * 20000))
    make = {"reset": reset_tables, "random": random_tables, "arm_reset": arm_reset_tables}[net]
    kw = dict(il_pu=1e-6) if net == "arm_reset" else {}
    T = make(rng, spc=spc, tick=tick, bs_pu=bs_pu, **BACKSTOP, **kw).replace(k_ch=k_ch)
    codes = step_codes(rng, spc, steps)
    run_composed(T, rfw.Firmware(T), codes, open_at=steps)
    fw, front, hist, cm, lock, bs = trainer_relay(relay, T, codes)
    assert fw.backstop_state == (bs.ref[0], False, 0)
    picked, fired, trips = [], [], []
    for n in range(steps):
        mag = front.step(n, codes[None, spc + n])
        hist.push(mag)
        obs = relay.build_observation(hist, np.array([True]), cm.remaining())
        _q, a = rfw.policy(T, obs)
        a = relay.supervise(a, mag, T["sup_pu"], held=lock.step(mag, hist.values[:, 0]))
        fires = bs.step(mag)
        live = ~cm.tripped
        trip = cm.step(a)
        direct = fires & live
        cm.tripped[direct] = True
        trip = trip | direct
        _action, _counter, fw_trip = fw.step(codes[spc + n], True)
        assert (fw.last.backstop, fw_trip, fw.last.tripped) == (bool(fires[0]), bool(trip[0]), bool(cm.tripped[0]))
        ref, up, timer = fw.backstop_state
        assert ref.view(np.uint32) == bs.ref[0].view(np.uint32) and (up, timer) == (bs.picked[0], bs.timer[0])
        picked.append(up)
        fired.append(fw.last.backstop)
        trips.append(fw_trip)
    if bs_pu > 1:
        assert not any(picked)
        return
    first = fired.index(True)
    assert any(picked[100:140]) and not any(picked[150:200]) and not any(fired[:200])   # dropped out in time
    assert picked[first - 40] is False and all(picked[first - 39:]) and all(fired[first:])
    assert 200 < first - 40 < 216 and fw.tripped
    assert sum(trips) == 1
    if net == "reset":
        assert trips.index(True) == first
    if net == "arm_reset":
        assert trips.index(True) < 100


def test_step_backstop_off_changes_nothing():
    """With ``bs_pu`` 0 the step backstop never fires, whatever its other fields: every output of
    rfw_step equals that of the same tables with other (off) backstop fields, on currents that would
    make it fire at a level."""
    rng = np.random.default_rng(45)
    spc, steps = 16, 300
    k_ch = np.full(rfw.N_CH, 2.0 / (spc * 16384 * 20000))
    T = random_tables(rng, spc=spc, tick=2, **BACKSTOP).replace(k_ch=k_ch)
    other = T.replace(bs_rise=np.float32(0), bs_drop=np.float32(0), bs_k=np.float32(0), bs_delay=0)
    codes = step_codes(rng, spc, steps)
    run_composed(T, rfw.Firmware(T), codes, open_at=250)
    fws = [rfw.Firmware(t) for t in (T, other)]
    for fw in fws:
        fw.prefill(codes[:spc], 0)
    for n in range(steps):
        for fw in fws:
            fw.step(codes[spc + n], n < 250)
        a, b = (fw.last for fw in fws)
        assert not a.backstop and not b.backstop
        for field in ("action", "supervised", "interlocked", "held", "counter", "trip", "tripped"):
            assert getattr(a, field) == getattr(b, field), field
        np.testing.assert_array_equal(a.q.view(np.uint32), b.q.view(np.uint32))
        np.testing.assert_array_equal(a.obs, b.obs)
        assert fws[0].backstop_state[1:] == fws[1].backstop_state[1:] == (False, 0)


# ------------------------------------------------------------------ parity with the trainer's relay


@pytest.mark.parametrize("spc", [8, 12, 16, 32, 64])
def test_frontend_equals_trainer(spc):
    relay = trainer_parts()
    rng = np.random.default_rng(100 + spc)
    b, t_len, n0 = 6, 250, int(rng.integers(-50, 50))
    k_ch = rng.uniform(0.3, 1.5, 6) * 2.0 / (spc * 16384 * 20000)
    k_ch[4] = 0.0
    pre = rng.integers(-32768, 32768, (b, spc, 6)).astype(np.int16)
    codes = rng.integers(-32768, 32768, (t_len, b, 6)).astype(np.int16)
    py = relay.FrontEnd(k_ch, spc)
    cs = [rfw.FrontEnd(k_ch, spc) for _ in range(b)]
    pu_py = py.prefill(pre, n0)
    np.testing.assert_array_equal(np.stack([c.prefill(pre[i], n0) for i, c in enumerate(cs)]), pu_py)
    for j in range(t_len):
        pu_py = py.step(n0 + j, codes[j])
        assert pu_py.dtype == np.float32
        np.testing.assert_array_equal(np.stack([c.step(codes[j, i]) for i, c in enumerate(cs)]), pu_py)


@pytest.mark.parametrize("tick", [1, 2, 3])
def test_counter_machine_equals_trainer(tick):
    relay = trainer_parts()
    rng = np.random.default_rng(200 + tick)
    b = 16
    p = np.full(11, 0.02)
    p[0], p[10] = 0.75, 0.07
    p /= p.sum()
    py = relay.CounterMachine(b, tick)
    cs = [rfw.CounterMachine(tick) for _ in range(b)]
    n_trips = 0
    for _ in range(300):
        a = rng.choice(11, size=b, p=p)
        trip_py = py.step(a)
        trip_c = np.array([c.step(int(a[i])) for i, c in enumerate(cs)])
        np.testing.assert_array_equal(trip_c, trip_py)
        state = np.array([c.state for c in cs])
        np.testing.assert_array_equal(state[:, 0], py.counter)
        np.testing.assert_array_equal(state[:, 1].astype(bool), py.active)
        np.testing.assert_array_equal(state[:, 2], py.phase)
        np.testing.assert_array_equal(state[:, 3].astype(bool), py.tripped)
        n_trips += int(trip_py.sum())
    assert n_trips >= b // 2


@pytest.mark.parametrize("net,il_pu,il_rise", [("random", 0.0, 0.0), ("random", 1.2, 0.0), ("random", 1.2, 1.3),
                                               ("arm_reset", 1.0, 0.0), ("arm_reset", 1.0, 1.3)])
def test_step_equals_trainer_pipeline(net, il_pu, il_rise):
    """Firmware.step == trainer FrontEnd + History + build_observation + C policy + trainer
    ResetInterlock and supervise (with and without the reset interlock, with and without its rise) +
    trainer counter; random tables, and ``arm_reset_tables`` (whose resets the interlock refuses)."""
    relay = trainer_parts()
    rng = np.random.default_rng(300)
    spc, tick = 16, 2
    if net == "random":
        T = random_tables(rng, spc=spc, tick=tick, sup_pu=1.0, il_pu=il_pu, il_rise=il_rise, il_k=1 / 64)
        acc = _ref_acc(T, random_obs(rng, T, 2000), "3")
        b3 = T["b3"] - acc.mean(axis=0) + np.where(np.arange(11) < 3, 0.8, 0.0) * acc.std(axis=0)
        T = T.replace(b3=np.rint(b3).astype(np.int64))
    else:
        T = arm_reset_tables(rng, spc=spc, tick=tick, sup_pu=1.0, il_pu=il_pu, il_rise=il_rise, il_k=1 / 64)
    codes = waveform_codes(rng, spc, 300)
    fw, front, hist, cm, lock, _bs = trainer_relay(relay, T, codes)
    held = sealed = fw_sealed = picked = 0
    for n in range(300):
        closed = np.array([n < 250])
        mag = front.step(n, codes[None, spc + n])
        hist.push(mag)
        obs = relay.build_observation(hist, closed, cm.remaining())
        q, a = rfw.policy(T, obs)
        chosen = a
        up = lock.step(mag, hist.values[:, 0])
        a = relay.supervise(a, mag, T["sup_pu"], held=up)
        sealed += int(chosen[0] == 10 and a[0] == 0)
        trip = cm.step(a)
        action, counter, fw_trip = fw.step(codes[spc + n], bool(closed[0]))
        np.testing.assert_array_equal(fw.last.obs, obs[0])
        np.testing.assert_array_equal(fw.last.q.view(np.uint32), q[0].view(np.uint32))
        assert (action, counter, fw_trip) == (int(a[0]), int(cm.counter[0]), bool(trip[0]))
        assert fw.last.held == bool(up[0])
        np.testing.assert_array_equal(fw.il_ref, lock.ref[0])
        held += fw.last.supervised
        fw_sealed += fw.last.interlocked
        picked += bool(up[0])
    assert fw_sealed == sealed and (picked > 0) == (il_pu > 0) and (sealed > 0) == (net == "arm_reset")
    assert 0 < held < 300 if net == "random" else fw.tripped   # the random waveforms cross the level


def arm_count_tables(rng: np.random.Generator, **kw) -> rfw.Tables:
    """``arm_reset_tables(rng, **kw)`` whose network sets 9 while the counter is 0 and counts down once
    armed: it trips unless something resets it."""
    T = arm_reset_tables(rng, **kw)
    w3 = np.zeros((rfw.N_ACT, rfw.H2), int)
    w3[0, 0] = 1                          # q[0] = 16 * counter
    b3 = np.full(rfw.N_ACT, -100)
    b3[9], b3[0] = 2, 0                   # counter 0 -> set 9, counter 0.25..9 -> countdown
    return T.replace(w3=w3, b3=b3)


@pytest.mark.parametrize("dr_rel", [0.0, 0.85])
def test_step_decline_reset_equals_trainer(dr_rel):
    """The decline reset (section 4a): a counting relay's action becomes reset where its current falls
    below ``dr_rel`` times its value three samples back (a fall to a quarter at sample 130), before the
    supervision and the interlock. C == the written-out reference (``run_composed``) == the trainer's relay
    (``trainer_steps``) at every step; off (0) it never acts."""
    relay = trainer_parts()
    rng = np.random.default_rng(45)
    spc, tick, steps = 16, 16, 300
    k_ch = np.full(rfw.N_CH, 2.0 / (spc * 16384 * 20000))
    T = arm_count_tables(rng, spc=spc, tick=tick, dr_rel=dr_rel).replace(k_ch=k_ch)
    t = np.arange(-spc, steps)
    amp = np.tile(rng.uniform(2000, 6000, 6), (len(t), 1))   # the currents 4 times up over 100 .. 129
    amp[:, :3] *= np.where((t >= 100) & (t < 130), 4.0, 1.0)[:, None]
    wave = np.sin(2 * np.pi * (t / spc)[:, None] + np.arange(6)) * amp + rng.normal(0, 50, amp.shape)
    codes = np.clip(np.rint(wave), -32768, 32767).astype(np.int16)
    run_composed(T, rfw.Firmware(T), codes, open_at=steps)
    declined = [out.declined for out in trainer_steps(relay, T, codes, steps)]
    assert any(declined) == (dr_rel > 0)
    assert not any(declined[:130])        # the rise and the load: no fall of 15% over three samples


def rearm_tables(rng: np.random.Generator, **kw) -> rfw.Tables:
    """``arm_reset_tables(rng, **kw)`` whose network sets 5 while the counter is below 1.5 (0 included)
    and counts down above: it re-arms on its last counter unit for ever unless its count is kept."""
    T = arm_reset_tables(rng, **kw)
    w3 = np.zeros((rfw.N_ACT, rfw.H2), int)
    w3[0, 0], w3[5, 0] = 1, -1            # q[0] = 16 * counter, q[5] = 48 - 16 * counter
    b3 = np.full(rfw.N_ACT, -100)
    b3[5], b3[0] = 48, 0
    return T.replace(w3=w3, b3=b3)


@pytest.mark.parametrize("tick", [1, 4])
@pytest.mark.parametrize("mc_on", [0, 1])
def test_step_monotone_countdown_equals_trainer(tick, mc_on):
    """The monotone countdown (section 4a): with ``mc_on`` a counting relay's "set k" above the units
    still to run becomes countdown, first, before the decline reset and the supervision. ``rearm_tables``
    re-arms on its last unit: off it never trips; on it trips 5 units after arming, each re-arm kept.
    C == the written-out reference (``run_composed``) == the trainer's relay (``trainer_steps``) at every step."""
    relay = trainer_parts()
    rng = np.random.default_rng(47)
    steps = 8 * tick + 8
    T = rearm_tables(rng, tick=tick, mc_on=mc_on)
    codes = waveform_codes(rng, 16, steps)
    actions, _held, _sealed = run_composed(T, rfw.Firmware(T), codes, open_at=steps)
    outs = list(trainer_steps(relay, T, codes, steps))
    kept, trips = [out.kept for out in outs], [out.trip for out in outs]
    assert actions[0] == 5 and any(kept) == bool(mc_on) and any(trips) == bool(mc_on)
    if mc_on:   # armed at step 0, kept from there on: the trip 5 units later, as a plain countdown
        assert trips.index(True) == 5 * tick
