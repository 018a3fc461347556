"""Firmware benchmark: instructions per relay step (callgrind) and per-observation policy latency of the
C firmware through cffi, onnxruntime (int8 QDQ) and torch (float), measured side by side in one run.

Setup, all in a scratch directory (nothing in the repo is written except ``firmware/build/``):

- Policy: ``runs/demo/policy_R5.pt`` if it exists and carries its relay calibration (a trained policy:
  the streams then use its channels, full scales, ``k_ch``, sampling and tick), otherwise a
  ``QNetwork`` with seeded random initialisation, every channel present (absent channels skip their
  magnitude: the worst case) and ``ObsNormalizer.fit_normal`` on the streams' normal-operation samples
  with the config's ``obs_clip`` and spread floors. Exported with ``export.pipeline.export_policy``
  (float ONNX, int8 QDQ, C tables), calibrated on the streams' observations.
- Sample streams: ``episodes`` episodes of ``episode_cycles`` cycles (``configs/quick.toml`` unless
  ``config``), each with its pre-fault cycle: load currents 0.5-1.3 pu, voltages ~1 pu, then (90% of
  episodes) a fault at a step drawn from ``fault_step_range``: one to three present phases,
  1.5 pu to the largest bolted fault current (log-uniform), voltage sag, lagging fault angle, decaying
  DC offset, white noise, 16-bit ADC codes with the full scales of doc section 6. The breaker is in the
  loop: after the relay's trip (plus the breaker operating time) its currents are noise only and the
  reported status is open.
- ``benchmarks/firmware_driver.c`` + generated tables + the streams as a C header, linked against
  ``firmware/build/librfw.a`` (``make -C firmware``, the firmware's own flags: -std=c99 -O2
  -ffp-contract=off ...). Its actions, counters, trips and the sums of the float32 Q-values' bit
  patterns are checked against the Python binding (``firmware.rfw.Firmware``) before anything is
  counted.
- ``valgrind --tool=callgrind``: instructions (Ir) of ``rfw_step`` per call, inclusive, split by its
  calls into the front end (``rfw_frontend_step``), the MLP (``rfw_policy_core``: normalization, clip,
  quantization, two int8 layers, the float output layer, argmax) and the counter machine
  (``rfw_counter_step``); ``other`` is the rest of ``rfw_step`` (argument and state checks, history and
  observation).
- Latency per observation (median over interleaved rounds of the mean over a loop): ``c`` = ``lib.rfw_policy``
  on one observation through cffi (raw observation: normalization included), ``c_batched`` =
  ``rfw_policy_batch`` over many observations, ``ort`` = ``InferenceSession.run`` of the int8 QDQ
  model on one normalized observation (CPU provider, one intra-op thread: faster than the default
  pool for one row), ``torch`` = the float network's forward on one normalized observation
  (``inference_mode``).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"
DRIVER = Path(__file__).resolve().parent / "firmware_driver.c"
CFLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-ffp-contract=off"]
RELAY = "BENCH"
DEMO_POLICY = ROOT / "runs" / "demo" / "policy_R5"
I_MAX_PU = 200.0  # largest (bolted) fault current, per unit of the load current reference


def _config(config) -> dict:
    from nestrelay.config import load_config  # the merged config (its presets and defaults)

    return load_config(config).data


# ------------------------------------------------------------------------------------------ streams


def full_scales_pu(i_max_pu: float = I_MAX_PU, adc_headroom: float = 1.25, v_fs_pu: float = 1.5,
                   present=(True,) * 6) -> np.ndarray:
    """Peak full scales (6,) in per unit of each channel's nominal (doc section 6); 0 = absent."""
    fs = np.array([adc_headroom * math.sqrt(2.0) * i_max_pu] * 3 + [v_fs_pu * math.sqrt(2.0)] * 3)
    return np.where(np.asarray(present, bool), fs, 0.0)


def _codes(x: np.ndarray, fs: np.ndarray) -> np.ndarray:
    """ADC codes (doc section 1): clamp(rne(x / fs * 32767), -32768, 32767); fs 0: absent, code 0."""
    safe = np.where(fs > 0, fs, 1.0)
    c = np.clip(np.rint(x / safe * 32767.0), -32768, 32767)
    return np.where(fs > 0, c, 0).astype(np.int16)


def make_streams(rng: np.random.Generator, spc: int, episodes: int, steps: int, fs: np.ndarray,
                 i_max_pu: float = I_MAX_PU, fault_steps=(16, 96), noise_pu: float = 0.002,
                 dc_tau_cycles: float = 1.5, p_no_fault: float = 0.1):
    """Sample streams in per unit (each channel's nominal is 1) with full scales ``fs`` (6,), absent
    channels (fs 0) giving code 0. Returns (prefill (E, N, 6), codes (E, T, 6), codes_open (E, T, 6)
    (the same samples with the relay's breaker open: currents noise only, voltages as before the
    fault), fault_step (E,) (-1: no fault)), all codes int16."""
    present_i = np.flatnonzero(fs[:3] > 0)
    w = 2.0 * math.pi / spc
    rot = np.exp(-2j * math.pi / 3 * np.arange(3))  # A, B, C
    t = np.arange(-spc, steps)
    prefill = np.empty((episodes, spc, 6), np.int16)
    codes = np.empty((episodes, steps, 6), np.int16)
    codes_open = np.empty((episodes, steps, 6), np.int16)
    fault_step = np.full(episodes, -1, dtype=np.int64)
    carrier = np.exp(1j * w * t)[:, None]
    for e in range(episodes):
        load = rng.uniform(0.5, 1.3) * (1 + 0.02 * rng.standard_normal(3))
        pf = rng.uniform(0.15, 0.6)  # load current angle (rad, lagging)
        v_pre = (1.0 + 0.02 * rng.standard_normal(3)) * rot
        i_pre = load * rot * np.exp(-1j * pf)
        i_f, v_f = i_pre.copy(), v_pre.copy()
        f = -1
        if rng.random() >= p_no_fault and len(present_i):
            f = int(rng.integers(fault_steps[0], fault_steps[1] + 1))
            n_ph = int(rng.choice([1, 2, 3], p=[0.6, 0.25, 0.15]))
            ph = rng.choice(present_i, size=min(n_ph, len(present_i)), replace=False)
            mag = math.exp(rng.uniform(math.log(1.5), math.log(i_max_pu)))
            ang = rng.uniform(1.1, 1.45)  # fault current lags its voltage by 63-83 degrees
            i_f[ph] = mag * (1 + 0.05 * rng.standard_normal(len(ph))) * rot[ph] * np.exp(-1j * ang)
            v_f[ph] = v_pre[ph] * rng.uniform(0.02, 0.9) * np.exp(-1j * rng.uniform(0, 0.3))
        fault_step[e] = f
        on = ((t >= f) & (f >= 0))[:, None]
        x = math.sqrt(2.0) * np.real(np.concatenate([np.where(on, i_f, i_pre), np.where(on, v_f, v_pre)],
                                                    axis=1) * carrier)
        if f >= 0:  # decaying DC offset: the current is continuous at inception
            step_i = math.sqrt(2.0) * np.real((i_f - i_pre) * np.exp(1j * w * f))
            decay = np.exp(-(t - f) / (dc_tau_cycles * spc))
            x[:, :3] -= np.where(on, step_i[None] * decay[:, None], 0.0)
        x_open = math.sqrt(2.0) * np.real(np.concatenate([np.zeros(3), v_pre])[None] * carrier)
        noise = noise_pu * fs[None] * rng.standard_normal(x.shape)
        c, c_open = _codes(x + noise, fs), _codes(x_open + noise, fs)
        prefill[e], codes[e], codes_open[e] = c[:spc], c[spc:], c_open[spc:]
    return prefill, codes, codes_open, fault_step


def stream_observations(k_ch, spc: int, prefill, codes, closed, fault_step, rng):
    """Raw observations (E*T, 26) of the streams through the trainer's front end (counter feature drawn
    0..9 so that calibration covers it) and the normal-operation mask (E*T,) (steps before the fault)."""
    from trainer.frontend import FrontEnd
    from trainer.observation import History, build_observation

    e, steps = codes.shape[:2]
    front, hist = FrontEnd(k_ch, spc), History(e)
    hist.prefill(front.prefill(prefill, 0))
    obs = np.empty((steps, e, 26), np.float32)
    for n in range(steps):
        hist.push(front.step(n, codes[:, n]))
        counter = np.where(rng.random(e) < 0.6, 0, rng.integers(1, 10, e))
        obs[n] = build_observation(hist, closed[:, n], counter)
    normal = (np.arange(steps)[:, None] < np.where(fault_step >= 0, fault_step, steps)[None])
    return obs.transpose(1, 0, 2).reshape(-1, 26), normal.T.reshape(-1)


# ------------------------------------------------------------------------------------------ policy


def trained_policy():
    """(net, normalizer, calibration dict, metadata, AgentConfig) of ``runs/demo/policy_R5`` if it
    exists, loads (hash-checked), carries its relay calibration and a config of this schema; else None."""
    from trainer.agent import AgentConfig
    from trainer.networks import load_checkpoint

    if not DEMO_POLICY.with_suffix(".pt").exists():
        return None
    try:
        net, norm, meta = load_checkpoint(DEMO_POLICY)
        agent = AgentConfig.from_mapping(meta.get("config", {}).get("agent", {}))
        cal = meta["calibration"]
        ok = (net.n_obs, net.n_act, tuple(net.hidden)) == (26, 11, (128, 64)) and len(cal["k_ch"]) == 6
        cal = {"k_ch": np.asarray(cal["k_ch"], np.float64), "full_scale": np.asarray(cal["full_scale"], float),
               "present": np.asarray(cal["present"], bool), "i_nom_a": float(cal["i_nom_a"]),
               "v_nom_v": float(cal["v_nom_v"]), "i_max_a": float(cal["i_max_a"])}
    except (ValueError, KeyError, TypeError) as exc:   # e.g. a checkpoint of an older config schema
        print(f"bench firmware: {DEMO_POLICY.relative_to(ROOT)}.pt not used ({str(exc).splitlines()[0]}); "
              "random-init policy instead", file=sys.stderr)
        return None
    return (net, norm, cal, meta, agent) if ok else None


def random_policy(seed: int, obs, normal, clip: float, floor, levels: int = 0):
    """A QNetwork with seeded random initialisation and ObsNormalizer.fit_normal on the streams."""
    import torch

    from trainer.networks import ObsNormalizer, QNetwork

    torch.manual_seed(seed)
    net = QNetwork(26, 11, (128, 64)).eval()
    return net, ObsNormalizer.fit_normal(obs, normal, 24, floor, clip, levels)


# ------------------------------------------------------------------------------------------ C build


def _c_array(a: np.ndarray) -> str:
    if a.ndim == 1:
        return "{" + ",".join(str(int(v)) for v in a) + "}"
    return "{" + ",\n".join(_c_array(r) for r in a) + "}"


def stream_header(prefill, codes, closed) -> str:
    e, steps = codes.shape[:2]
    return (
        "/* generated by benchmarks/firmware.py */\n#include <stdint.h>\n"
        f"#define BENCH_EPISODES {e}u\n#define BENCH_STEPS {steps}u\n#define BENCH_SPC {prefill.shape[1]}u\n"
        f"static const int16_t bench_prefill[{e}][{prefill.shape[1]}][6] = {_c_array(prefill)};\n"
        f"static const int16_t bench_codes[{e}][{steps}][6] = {_c_array(codes)};\n"
        f"static const int bench_closed[{e}][{steps}] = {_c_array(closed.astype(int))};\n"
    )


def build_driver(tmp: Path, artifacts: dict[str, bytes], header: str) -> Path:
    r = subprocess.run(["make", "-C", str(FIRMWARE)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"firmware build failed: {r.stderr.strip() or r.stdout.strip()}")
    for name in (f"rfw_tables_{RELAY}.h", f"rfw_tables_{RELAY}.c"):
        (tmp / name).write_bytes(artifacts[name])
    (tmp / "bench_stream.h").write_text(header)
    exe = tmp / "rfw_bench"
    cmd = ["gcc", *CFLAGS, "-I", str(FIRMWARE / "include"), "-I", str(tmp), str(DRIVER),
           str(tmp / f"rfw_tables_{RELAY}.c"), str(FIRMWARE / "build" / "librfw.a"), "-lm", "-o", str(exe)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"driver build failed: {r.stderr.strip()}")
    return exe


def closed_loop(tables, prefill, codes, codes_open, op_steps: int):
    """Run the streams through the Python binding of the firmware with the breaker in the loop: a trip
    at step n opens the relay's breaker at n + op_steps (doc section 5): from the next sample on the
    samples are ``codes_open`` and the reported status is open. Returns (codes (E, T, 6) as fed,
    closed (E, T) bool as reported, the driver's expected output lines)."""
    from firmware import rfw

    fw = rfw.Firmware(tables)
    fed = codes.copy()
    closed = np.ones(codes.shape[:2], dtype=bool)
    lines = []
    for e in range(codes.shape[0]):
        fw.prefill(prefill[e], 0)
        acts, ctrs, trips, qsum, open_from = [], [], 0, 0, None
        for n in range(codes.shape[1]):
            if open_from is not None and n >= open_from:
                fed[e, n] = codes_open[e, n]
                closed[e, n] = False
            a, c, tr = fw.step(fed[e, n], bool(closed[e, n]))
            if tr and open_from is None:
                open_from = n + op_steps + 1
            acts.append(chr(ord("a") + a))
            ctrs.append(str(c))
            trips += int(tr)
            qsum += int(fw.last.q.view(np.uint32).astype(np.uint64).sum())  # the driver's unsigned sum
        lines.append(f"E {''.join(acts)} {''.join(ctrs)} {trips} {qsum}")
    return fed, closed, lines


# ------------------------------------------------------------------------------------------ callgrind


def parse_callgrind(text: str) -> tuple[dict[str, int], dict[tuple[str, str], list[int]]]:
    """(self Ir per function, {(caller, callee): [calls, inclusive Ir]}) of a callgrind.out file (the
    first event column; name compression "(id) name" understood; positions ignored)."""
    names: dict[str, str] = {}

    def name(s: str) -> str:
        s = s.strip()
        m = re.match(r"^\((\d+)\)(?:\s+(.*))?$", s)
        if not m:
            return s
        if m.group(2) is not None:
            names[m.group(1)] = m.group(2)
        return names.get(m.group(1), s)

    self_ir: dict[str, int] = defaultdict(int)
    edges: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0])
    fn = callee = None
    pending = None
    for line in text.splitlines():
        if not line or line[0] == "#":
            continue
        if line.startswith("fn="):
            fn = name(line[3:])
        elif line.startswith("cfn="):
            callee = name(line[4:])
        elif line.startswith("calls="):
            pending = int(line[6:].split()[0])
        elif line[0].isdigit() or line[0] in "+-*":
            parts = line.split()
            cost = int(parts[1]) if len(parts) > 1 else 0
            if pending is not None:
                edge = edges[(fn, callee)]
                edge[0] += pending
                edge[1] += cost
                pending = None
            else:
                self_ir[fn] += cost
    return dict(self_ir), dict(edges)


def callgrind_step_cost(exe: Path, tmp: Path) -> tuple[dict, list[str]]:
    if shutil.which("valgrind") is None:
        raise RuntimeError("valgrind is not installed")
    out = tmp / "callgrind.out"
    r = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", "--compress-strings=no",
                        "--compress-pos=no", str(exe)], capture_output=True, text=True, cwd=tmp)
    if r.returncode != 0:
        raise RuntimeError(f"callgrind run failed: {r.stderr.strip()[-500:]}")
    self_ir, edges = parse_callgrind(out.read_text())
    calls = sum(c for (caller, callee), (c, _) in edges.items() if callee == "rfw_step")
    if calls == 0:
        raise RuntimeError("callgrind recorded no rfw_step calls")
    step_edges = {callee: v for (caller, callee), v in edges.items() if caller == "rfw_step"}
    total = self_ir.get("rfw_step", 0) + sum(ir for _, ir in step_edges.values())

    def part(callee: str) -> int:
        """The inclusive cost of ``callee`` and of its GCC clones (``callee.avx2``, ``callee.default``:
        a function compiled for several targets, one chosen at load time)."""
        hits = [v for name, v in step_edges.items() if name == callee or name.startswith(callee + ".")]
        c, ir = sum(h[0] for h in hits), sum(h[1] for h in hits)
        if c != calls:
            raise RuntimeError(f"rfw_step called {callee} {c} times in {calls} steps (inlined or renamed?)")
        return ir

    fe, mlp, cm = part("rfw_frontend_step"), part("rfw_policy_core"), part("rfw_counter_step")
    per = {"front_end": fe / calls, "mlp": mlp / calls, "counter": cm / calls,
           "other": (total - fe - mlp - cm) / calls}
    return {"calls": calls, "per_step": total / calls, "split": per}, r.stdout.splitlines()


# ------------------------------------------------------------------------------------------ latency


def _time_us(loop, n: int) -> float:
    t0 = time.perf_counter_ns()
    loop()
    return (time.perf_counter_ns() - t0) / n / 1000.0


def latencies(tables, qdq: bytes, net, xn: np.ndarray, raw: np.ndarray, quick: bool) -> dict:
    """Per-observation latency (us) of the four paths, timed in interleaved rounds (so that machine
    load hits all alike); the median over rounds of each path's mean over its loop."""
    import onnxruntime as ort
    import torch

    from export.onnx_export import ort_session_options
    from firmware import rfw

    n_one, n_batch, rounds = (300, 20_000, 5) if quick else (2000, 100_000, 11)
    t = tables.to_cdata()
    ffi, lib = rfw.ffi, rfw.lib
    idx = np.arange(n_one) % len(raw)
    obs_c = [ffi.new("float[26]", raw[i].tolist()) for i in idx]
    q = ffi.new("float[11]")
    a = ffi.new("int *")
    policy, batch = lib.rfw_policy, lib.rfw_policy_batch
    if policy(t, obs_c[0], q, a) != lib.RFW_OK:
        raise RuntimeError("rfw_policy refused the benchmark tables")

    big = np.ascontiguousarray(np.resize(raw, (n_batch, 26)))
    qb = np.empty((n_batch, 11), np.float32)
    ab = np.empty(n_batch, np.int32)
    p_obs = ffi.cast("float *", ffi.from_buffer(big))
    p_q = ffi.cast("float *", ffi.from_buffer(qb, require_writable=True))
    p_a = ffi.cast("int32_t *", ffi.from_buffer(ab, require_writable=True))

    so = ort_session_options()          # the options the parity tests run ORT with
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(qdq, so, providers=["CPUExecutionProvider"])
    in_name = sess.get_inputs()[0].name
    feeds = [{in_name: np.ascontiguousarray(xn[i : i + 1])} for i in idx]
    run = sess.run
    rows_t = [torch.from_numpy(np.ascontiguousarray(xn[i : i + 1])) for i in idx]
    net.eval()

    def c_loop():
        for o in obs_c:
            policy(t, o, q, a)

    def c_batched_loop():
        batch(t, p_obs, n_batch, p_q, p_a)

    def ort_loop():
        for f in feeds:
            run(None, f)

    def torch_loop():
        with torch.inference_mode():
            for x in rows_t:
                net(x)

    loops = {"c": (c_loop, n_one), "c_batched": (c_batched_loop, n_batch), "ort": (ort_loop, n_one),
             "torch": (torch_loop, n_one)}
    for loop, _n in loops.values():  # warm-up
        loop()
    times: dict[str, list[float]] = {k: [] for k in loops}
    for _ in range(rounds):
        for k, (loop, n) in loops.items():
            times[k].append(_time_us(loop, n))
    return {k: statistics.median(v) for k, v in times.items()}


# ------------------------------------------------------------------------------------------ run


def run(quick: bool = False, config=None, seed=None) -> dict:
    import logging

    from export.ctables import RelayRules, tables_fields
    from export.pipeline import export_policy, normalizer_params
    from export.quantize import qdq_to_params
    from firmware import rfw
    from trainer.agent import AgentConfig
    from trainer.frontend import k_channel

    cfg = _config(config)
    samp, scen, wave = (cfg.get(k, {}) for k in ("sampling", "scenario", "waveform"))
    agent = AgentConfig.from_mapping(cfg.get("agent", {}))
    seed = 0 if seed is None else int(seed)
    rng = np.random.default_rng(seed)
    trained = trained_policy()
    if trained is not None:  # the streams this relay was trained for: its channels and calibration
        net, normalizer, cal, meta, agent = trained
        samp = dict(samp, **meta.get("config", {}).get("sampling", {}))
        nom = np.array([cal["i_nom_a"]] * 3 + [cal["v_nom_v"]] * 3)
        fs = np.where(cal["present"], cal["full_scale"] / nom, 0.0)
        k_ch, i_max_pu = cal["k_ch"], cal["i_max_a"] / cal["i_nom_a"]
        sup_pu = cal.get("sup_pu", 0.0)   # policies saved before the supervision (section 4a): off
        il_pu = cal.get("il_pu", 0.0)     # and before the reset interlock
        bs_pu = cal.get("bs_pu", 0.0)     # and before the step backstop
        bs_delay = int(cal.get("bs_delay_steps", 1))
        dr_rel = cal.get("dr_rel", 0.0)   # and before the decline reset
        mc_on = int(cal.get("mc_on", False))   # and before the monotone countdown
        source = f"trained ({DEMO_POLICY.relative_to(ROOT)}.pt)"
    spc = int(samp.get("samples_per_cycle", 16))
    steps = int(samp.get("episode_cycles", 12)) * spc
    if trained is None:
        fs = full_scales_pu(I_MAX_PU, float(wave.get("adc_headroom", 1.25)), float(wave.get("v_fs_pu", 1.5)))
        k_ch, i_max_pu = k_channel(fs, np.ones(6), spc), I_MAX_PU
        sup_pu = il_pu = bs_pu = 0.0   # no plant, no normal-operation peak: the supervision, interlock, backstop off
        bs_delay, dr_rel, mc_on = 1, 0.0, 0
        source = f"random init (seed {seed})"
    episodes = 4 if quick else 12
    lo, hi = scen.get("fault_step_range", (16, 96))
    prefill, codes, codes_open, fault_step = make_streams(
        rng, spc, episodes, steps, fs, i_max_pu, (min(lo, steps - 1), min(hi, steps - 1)),
        noise_pu=float(wave.get("noise_pu", 0.002)), dc_tau_cycles=float(wave.get("dc_tau_cycles", 1.5)))
    raw, normal = stream_observations(k_ch, spc, prefill, codes, np.ones(codes.shape[:2], bool), fault_step,
                                      rng)
    if trained is None:
        net, normalizer = random_policy(seed, raw, normal, agent.obs_clip, agent.std_floors(), agent.input_levels)
    rules = RelayRules(sup_pu=sup_pu, il_pu=il_pu, il_rel=agent.reset_interlock_rel,   # section 4a
                       il_rise=agent.reset_interlock_rise, il_k=agent.il_k(spc),
                       il_v_hold=agent.reset_interlock_v_hold_pu, il_v_rise=agent.reset_interlock_v_rise_pu,
                       bs_pu=bs_pu, bs_rise=agent.backstop_rise, bs_drop=agent.backstop_drop, bs_k=agent.bs_k(spc),
                       bs_delay=bs_delay, dr_rel=dr_rel, mc_on=mc_on)
    t0 = time.perf_counter()
    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)  # onnxruntime's quantizer suggests pre-processing on the root logger
    try:
        arts = export_policy(RELAY, net, normalizer, raw, k_ch, spc, agent.tick, f"benchmarks/firmware.py, {source}",
                             rules=rules)
    finally:
        logging.disable(previous)
    export_s = time.perf_counter() - t0
    qdq = arts[f"policy_{RELAY}.int8.onnx"]
    mean, inv_std, clip, _step = normalizer_params(normalizer)
    fields = tables_fields(qdq_to_params(qdq), mean, inv_std, k_ch, spc, agent.tick, obs_clip=clip, rules=rules)
    tables = rfw.Tables.from_arrays({k: v for k, v in fields.items() if k != "checksum"})
    if int(tables["checksum"]) != int(fields["checksum"]):
        raise RuntimeError("table checksum differs between export and firmware binding")
    fed, closed, expected = closed_loop(tables, prefill, codes, codes_open, agent.op_steps(spc))

    with tempfile.TemporaryDirectory(prefix="rfw-bench-") as d:
        tmp = Path(d)
        exe = build_driver(tmp, arts, stream_header(prefill, fed, closed))
        native = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.splitlines()
        if native != expected:
            raise RuntimeError("C driver output differs from the Python binding of the firmware")
        cost, cg_lines = callgrind_step_cost(exe, tmp)
        if cg_lines != expected:
            raise RuntimeError("C driver output under callgrind differs from the Python binding")

    xn = np.ascontiguousarray(normalizer.apply(raw), np.float32)
    lat = latencies(tables, qdq, net, xn, raw, quick)
    summary = json.loads(arts[f"summary_{RELAY}.json"])
    actions = {ord(ch) - ord("a") for line in expected for ch in line.split()[1]}
    return {
        "instructions_per_step": int(round(cost["per_step"])),
        "instructions": {k: int(round(v)) for k, v in cost["split"].items()},
        "latency_us": {k: round(v, 3) for k, v in lat.items()},
        "ort_over_c": round(lat["ort"] / lat["c"], 2),
        "torch_over_c": round(lat["torch"] / lat["c"], 2),
        "goals": {"instructions_per_step_max": 15000, "ort_over_c_min": 10.0},
        "setup": {
            "policy": source,
            "channels_present": [bool(v) for v in fs > 0],
            "steps_counted": cost["calls"],
            "episodes": episodes,
            "fault_episodes": int((fault_step >= 0).sum()),
            "trips": sum(int(line.split()[3]) for line in expected),
            "actions_seen": sorted(actions),
            "samples_per_cycle": spc,
            "cflags": " ".join(CFLAGS),
            "compiler": "gcc " + subprocess.run(["gcc", "-dumpfullversion"], capture_output=True,
                                                text=True).stdout.strip(),
            "obs_clip": float(fields["obs_clip"]),
            "reference_eq_ort": summary["parity"]["reference_eq_ort_outputs"] == summary["parity"]["outputs"],
            "export_s": round(export_s, 2),
            "cpu_count": os.cpu_count(),
        },
    }


if __name__ == "__main__":
    import sys

    print(json.dumps({"firmware": run(quick="--quick" in sys.argv)}, indent=2))
