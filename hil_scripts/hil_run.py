"""A hardware-in-the-loop run: the plant, every relay node and every breaker node in a process of its own,
on a real bus (SocketCAN's vcan0, or python-can's udp_multicast inside a network namespace this script
makes), paced by the wall clock at the sample rate.

The plant process (this one) is the bench: it samples the feeder every 1/960 s and hands each relay
its six ADC codes and its breaker's position through a pipe (the analog outputs and binary inputs of
a bench, not CAN); breakers report their opening to it the same way (their position wired back).
The relays run the whole C firmware and send sealed trip frames and heartbeats on the bus; the
breakers act on valid trip frames only. A monitor thread logs every frame (candump format).

Reported (JSON on stdout and in ``--out``/hil.json): faults cleared by primary and backup, uncleared;
trip-frame latency across processes (relay's send -> breaker's receive: p50, p99, max) and every
frame's latency to the monitor by kind; the relays' lateness on their samples (jitter: p50, p99,
max) and deadline misses (a sample handled more than one sample period late; the plant's too); every
listener's heartbeat watch (breakers watch their relay, relays the relays downstream): heartbeats
missed and silences noticed.

``--inject silent=RELAY`` kills that relay's process (SIGKILL) at the first fault's inception, or
``--kill-at S`` seconds after the first sample: it takes no more samples and sends nothing, so its
faults are left to the relay upstream, and its breaker and that relay count its missing heartbeats.

    .venv/bin/python hil_scripts/hil_run.py --policies runs/x --bus udp_multicast --episodes 10
    .venv/bin/python hil_scripts/hil_run.py --policies runs/x --bus socketcan --channel vcan0   (in the VM)
    .venv/bin/python hil_scripts/hil_run.py --policies runs/x --episodes 6 --inject silent=R4
"""

from __future__ import annotations

import argparse
import heapq
import json
import multiprocessing as mp
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from export.common import write_atomic  # noqa: E402 - after the repository is on the path
from nestrelay.cli import OneLineParser  # noqa: E402
from nestrelay.errors import UserError  # noqa: E402


class ProcRuntime:
    """A node's runtime in its own process: frames go straight onto the bus, timers run on the
    shared monotonic clock (seconds since the run's ``t0``)."""

    def __init__(self, bus, t0: float, plant_pipe=None):
        self.bus, self.t0, self.plant_pipe = bus, t0, plant_pipe
        self.timers: list = []
        self.sent: list = []          # (id, data, t) of every frame sent
        self._seq = 0

    def now(self) -> float:
        return time.monotonic() - self.t0

    def send(self, sender, msg, t_s) -> None:
        self.bus.send(msg)
        self.sent.append((msg.arbitration_id, bytes(msg.data), self.now()))

    def at(self, t_s, fn) -> None:
        heapq.heappush(self.timers, (t_s, self._seq, fn))
        self._seq += 1

    def breaker_opened(self, relay, t_s) -> None:
        self.plant_pipe.send(("open", relay, t_s))

    def run_due(self) -> float:
        """Run the timers that are due; the seconds to the next one (0.002 at most)."""
        while self.timers and self.timers[0][0] <= self.now():
            t, _, fn = heapq.heappop(self.timers)
            fn(t)
        return min(0.002, max(0.0, self.timers[0][0] - self.now())) if self.timers else 0.002


def _bus(kind: str, channel):
    from emulator.can.bus import BusKind, open_bus

    return open_bus(BusKind.parse(kind), channel)


def _watches(codec, watched, cfg, t_s):
    """Heartbeat watches of the relays ``watched`` (indices), started at ``t_s``: a listener's watch
    runs for the whole run, as the co-simulation's do."""
    from emulator.can.codec import FrameKind
    from emulator.nodes import HeartbeatWatch

    return [HeartbeatWatch(codec.frame_id(FrameKind.HEARTBEAT, r), cfg.heartbeat_ms / 1e3, cfg.heartbeat_timeout, t_s)
            for r in watched]


def _watch_report(watches, watched) -> list:
    return [{"relay": int(r), "missed": w.missed, "detected": w.detected} for r, w in zip(watched, watches,
                                                                                          strict=True)]


def relay_process(r, name, arrays, keys_file, names, cfg, t0, pipe, kind, channel, children):
    """Relay ``r``: its firmware on the plant's samples (through ``pipe``), trip frames and heartbeats
    on the bus (from its first episode on, every ``heartbeat_ms``, with its firmware's last output),
    and a watch on the heartbeats of the relays downstream (``children``)."""
    from emulator.can.codec import Codec
    from emulator.can.secoc import KeyStore, Sealer
    from emulator.nodes import RelayNode
    from firmware.rfw import Firmware, Tables

    keys = KeyStore.load(keys_file, names)
    fw = Firmware(Tables.from_arrays(arrays))
    bus = _bus(kind, channel)
    rt = ProcRuntime(bus, t0)
    codec = Codec.default()
    node = RelayNode(r, name, codec, Sealer(r, keys), cfg, rt)
    watches: list = []
    late, trips = [], []
    hb_s = cfg.heartbeat_ms / 1e3

    def beat(t):
        if fw.last is not None:
            node.heartbeat(rt.now(), fw.last)
        for w in watches:
            w.check(rt.now())
        rt.at(t + hb_s, beat)

    while True:
        if pipe.poll(rt.run_due()):
            m = pipe.recv()
            if m[0] == "sample":
                _, n, codes, closed, t_due = m
                _, _, trip = fw.step(codes, closed)
                late.append(rt.now() - t_due)
                if trip:
                    trips.append(n)
                    node.trip(rt.now(), fw.last.backstop)
            elif m[0] == "reset":
                fw.prefill(m[1], 0)
                node.reset()
                if node._episode == 1:          # the first episode: heartbeats and watches start
                    watches = _watches(codec, children, cfg, rt.now())
                    rt.at(rt.now() + hb_s, beat)
            elif m[0] == "stop":
                pipe.send({"sent": rt.sent, "late": late, "trips": trips,
                           "watches": _watch_report(watches, children)})
                bus.shutdown()
                return
        while (frame := bus.recv(timeout=0)) is not None:
            for w in watches:
                w.seen(frame, rt.now())


def breaker_process(r, keys_file, names, cfg, op_time_s, window_s, t0, pipe, kind, channel):
    """Breaker ``r``: acts on valid trip frames from its relay only, and watches its relay's heartbeats
    from the first episode on."""
    from emulator.can.codec import Codec
    from emulator.can.secoc import KeyStore, Sealer, Verifier
    from emulator.nodes import BreakerNode

    keys = KeyStore.load(keys_file, names)
    bus = _bus(kind, channel)
    rt = ProcRuntime(bus, t0, plant_pipe=pipe)
    codec = Codec.default()
    node = BreakerNode(r, f"breaker_{r}", codec, Sealer(r, keys), Verifier(keys, window_s), op_time_s,
                       cfg, rt)
    watches: list = []
    hb_s = cfg.heartbeat_ms / 1e3

    def check(t):
        watches[0].check(rt.now())
        rt.at(t + hb_s, check)

    received = []
    while True:
        wait = rt.run_due()
        if pipe.poll(0):
            m = pipe.recv()
            if m[0] == "reset":
                node.reset(m[1], rt.now())
                if not watches:
                    watches = _watches(codec, [r], cfg, rt.now())
                    rt.at(rt.now() + hb_s, check)
            elif m[0] == "stop":
                pipe.send({"sent": rt.sent, "received": received, "rejected": dict(node.rejected),
                           "watches": _watch_report(watches, [r])})
                bus.shutdown()
                return
        frame = bus.recv(timeout=wait)
        if frame is not None:
            t = rt.now()
            if frame.arbitration_id == node.trip_id:
                received.append((frame.arbitration_id, bytes(frame.data), t))
            node.on_frame(frame, t)
            for w in watches:
                w.seen(frame, t)


def _stats_ms(x) -> dict:
    x = np.asarray(x, dtype=float) * 1e3
    if x.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    return {"p50": round(float(np.percentile(x, 50)), 3), "p99": round(float(np.percentile(x, 99)), 3),
            "max": round(float(x.max()), 3), "n": int(x.size)}


def run(args) -> dict:
    import can

    from emulator.can.codec import Codec
    from emulator.nodes import PlantNode
    from nestrelay.config import load_config
    from nestrelay.emulation import emulator_config, feeder_setup, load_keys
    from nestrelay.export_stage import firmware_bank
    from nestrelay.pipeline import build_setup_or_fail, eval_config, int8_policies_for
    from trainer import evaluate as ev

    config = load_config(args.config)
    plant = build_setup_or_fail(config)
    names = plant.section.names
    R = len(names)
    ecfg = eval_config(config, args.episodes)
    cfg = emulator_config(config)
    int8 = int8_policies_for(Path(args.policies))
    if int8 is None:
        raise UserError(f"--policies: no export in {Path(args.policies) / 'export'} (run nestrelay export first)")
    firmware_bank(plant, int8)                     # the tables hold the plant's section 4a rules
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _, keys_file = load_keys(None, names, out)
    setup = feeder_setup(plant, ecfg)
    dt = setup.dt_s
    scen, who, s = ev.table_draw(plant, args.cls, args.episodes, int(config.data["nested"]["seed"]) + 100)
    ctx = mp.get_context("fork")
    t0 = time.monotonic()
    silent = silent_relay(args.inject, names)
    children = [tuple(c for c in range(R) if setup.parents[c] == r) for r in range(R)]
    relays, breakers, procs, relay_procs = [], [], [], []
    for r, name in enumerate(names):
        a, b = ctx.Pipe()
        p = ctx.Process(target=relay_process, daemon=True,
                        args=(r, name, dict(int8[name].tables.arrays), keys_file, names, cfg, t0, b, args.bus,
                              args.channel, children[r]))
        relays.append(a)
        procs.append(p)
        relay_procs.append(p)
        a, b = ctx.Pipe()
        p = ctx.Process(target=breaker_process, args=(r, keys_file, names, cfg, setup.op_steps * dt,
                                                      cfg.freshness_window_ms / 1e3, t0, b, args.bus, args.channel),
                        daemon=True)
        breakers.append(a)
        procs.append(p)
    for p in procs:
        p.start()
    bus = _bus(args.bus, args.channel)
    mon = _bus(args.bus, args.channel)
    log = can.Logger(str(out / "hil.log"))
    seen, stop = [], threading.Event()

    def monitor():
        while not stop.is_set():
            f = mon.recv(timeout=0.05)
            if f is not None:
                seen.append((f.arbitration_id, bytes(f.data), time.monotonic() - t0))
                log.on_message_received(f)

    th = threading.Thread(target=monitor, daemon=True)
    th.start()

    prt = ProcRuntime(bus, t0)
    marker = PlantNode(Codec.default(), prt)
    time.sleep(1.0)                                 # every node up and listening
    src = setup.stepper
    src.presolve(scen, np.arange(len(scen)))
    misses, episodes = 0, []
    alive = np.ones(R, dtype=bool)
    killed_at_s, t_first = None, None

    def kill(t_s):
        """The silent relay's process killed (SIGKILL): it sends nothing more, and takes no samples."""
        nonlocal killed_at_s
        relay_procs[silent].kill()
        relay_procs[silent].join()
        alive[silent], killed_at_s = False, t_s

    for b in range(len(scen)):
        scen1 = scen.subset(np.array([b]))
        pre = src.reset(scen1, ev.episode_noise(plant, s, [b]), [b])
        stuck = np.asarray(scen1.breaker_fail[0], dtype=bool)
        for r in range(R):
            if alive[r]:
                relays[r].send(("reset", pre[0, r]))
            breakers[r].send(("reset", bool(stuck[r])))
        marker.fault_marker(prt.now(), 0, -1, b)
        time.sleep(0.02)
        t_start = prt.now() + 0.005
        closed = np.ones(R, dtype=bool)
        owner, f = int(scen1.owner[0]), int(src.fault_step[0])
        full = not bool(src.has_fault[0]) or owner < 0
        last, n = setup.horizon_steps - 1, 0
        while n <= last:
            t_due = t_start + n * dt
            while prt.now() < t_due:
                left = t_due - prt.now()
                if left > 0.0005:
                    time.sleep(left - 0.0004)
            if prt.now() - t_due > dt:
                misses += 1
            opening = np.zeros((1, R), dtype=bool)
            for r in range(R):
                while breakers[r].poll():
                    m = breakers[r].recv()
                    if m[0] == "open":
                        opening[0, m[1]] = True
            if opening.any():
                src.end_step(n - 1, opening)
                closed &= ~opening[0]
            if not full and src.cleared_step[0] >= 0:
                last = min(last, int(src.cleared_step[0]) + setup.settle_steps)
            if src.has_fault[0] and n == f:
                marker.fault_marker(t_due - dt, int(scen1.faults.ftype[0]), owner, b)
            t_first = t_due if t_first is None else t_first
            if silent is not None and killed_at_s is None and (
                    src.has_fault[0] and n == f if args.kill_at == KILL_AT_FAULT
                    else t_due - t_first >= float(args.kill_at)):
                kill(t_due - t_first)
            codes = src.codes(n, n + 1)[0, 0]
            for r in np.flatnonzero(alive):
                relays[r].send(("sample", n, codes[r], bool(closed[r]), t_due))
            n += 1
        episodes.append({"owner": owner, "cleared_step": int(src.cleared_step[0]),
                         "cleared_by": int(src.cleared_by[0]), "stuck": stuck.tolist(),
                         "beyond": bool(owner >= 0 and stuck[src.clears[owner + 1]].all())})
    # every listener had time to notice a relay silent since the last episode
    time.sleep(0.2 if killed_at_s is None else (cfg.heartbeat_timeout + 1) * cfg.heartbeat_ms / 1e3)
    live = [relays[r] for r in np.flatnonzero(alive)]
    for pipe in (*live, *breakers):
        pipe.send(("stop",))
    results = [pipe.recv() for pipe in (*live, *breakers)]
    stop.set()
    th.join()
    log.stop()
    for p in procs:
        p.join(timeout=5)
    bus.shutdown()
    mon.shutdown()
    rel, brk = results[:len(live)], results[len(live):]
    listeners = [(names[r], res) for r, res in zip(np.flatnonzero(alive), rel, strict=True)] \
        + [(f"breaker_{names[r]}", res) for r, res in enumerate(brk)]
    sent = {(i, d): t for res in results for i, d, t in res["sent"]}
    got = {(i, d): t for i, d, t in seen}
    trip_lat = [t - sent[(i, d)] for res in brk for i, d, t in res["received"] if (i, d) in sent]
    codec = Codec.default()
    by_kind: dict = {}
    for key, t in got.items():
        if key in sent:
            by_kind.setdefault(codec.frame_kind(key[0]).value, []).append(t - sent[key])
    late = np.concatenate([np.asarray(r_["late"]) for r_ in rel]) if rel else np.zeros(0)
    faults = [e for e in episodes if e["owner"] >= 0]
    cleared = [e for e in faults if e["cleared_step"] >= 0]
    return {"hil": {
        "episodes": len(episodes), "class": args.cls, "bus": args.bus, "channel": args.channel, "clock": "realtime",
        "processes": len(procs) + 1, "faults": len(faults),
        "cleared_primary": sum(e["cleared_by"] == e["owner"] for e in cleared),
        "cleared_backup": sum(e["cleared_by"] != e["owner"] for e in cleared),
        "faults_beyond_protection": sum(e["beyond"] and e["cleared_step"] < 0 for e in faults),
        "uncleared": sum(not e["beyond"] and e["cleared_step"] < 0 for e in faults),
        "trip_frame_latency_ms": _stats_ms(trip_lat),
        "frame_latency_ms": {k: _stats_ms(v) for k, v in sorted(by_kind.items())},
        "sample_lateness_ms": _stats_ms(late), "deadline_misses": {
            "plant": misses, "relays": int((late > dt).sum()), "samples": int(late.size)},
        "frames_logged": len(seen), "rejected": [b_["rejected"] for b_ in brk],
        "silent": None if silent is None else {"relay": names[silent], "kill_at": args.kill_at,
                                               "killed_at_s": None if killed_at_s is None else round(killed_at_s, 4)},
        "heartbeat_watches": [{"listener": who, **w, "relay": names[w["relay"]]} for who, res in listeners
                              for w in res["watches"]],
        "log": str(out / "hil.log")}}


KILL_AT_FAULT = "fault"


def silent_relay(inject: str | None, names) -> int | None:
    """The relay ``--inject silent=RELAY`` names (its index), or None; the HIL run injects nothing else."""
    if inject is None:
        return None
    from emulator.config import EmulatorError
    from emulator.inject import InjectKind, parse_inject

    try:
        i = parse_inject(inject, names)
    except EmulatorError as exc:
        raise SystemExit(f"hil_run: {exc}") from None
    if i.kind is not InjectKind.SILENT:
        raise SystemExit(f"hil_run: --inject {inject!r}: the HIL run injects silent=RELAY only (the emulator "
                         "injects the rest: nestrelay emulate --inject)")
    return list(names).index(i.value)


def kill_at(text: str) -> str:
    """``--kill-at``: 'fault' or seconds >= 0."""
    if text == KILL_AT_FAULT:
        return text
    try:
        if float(text) >= 0:
            return text
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"{text!r}: '{KILL_AT_FAULT}' or seconds >= 0")


def in_private_netns() -> bool:
    from emulator.can.bus import require_private_net_ns

    try:
        require_private_net_ns()
        return True
    except ValueError:
        return False


def main(argv=None) -> int:
    p = OneLineParser(prog="hil_run", description=__doc__.splitlines()[0])
    p.add_argument("--policies", required=True)
    p.add_argument("--config", default=None)
    p.add_argument("--bus", default="udp_multicast", choices=("socketcan", "udp_multicast"))
    p.add_argument("--channel", default=None)
    p.add_argument("--class", dest="cls", default="local_fault",
                   choices=("local_fault", "backup", "remote_fault", "no_fault"))
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", default="runs/hil")
    p.add_argument("--inject", default=None, metavar="silent=RELAY",
                   help="kill that relay's process mid-run (see --kill-at); its breaker and the relay upstream "
                        "count its missing heartbeats")
    p.add_argument("--kill-at", type=kill_at, default=KILL_AT_FAULT,
                   help="when the silent relay's process is killed: 'fault' (the first fault's inception, the "
                        "default) or seconds after the first episode's first sample")
    args = p.parse_args(argv)
    if args.bus == "udp_multicast" and not in_private_netns():
        import shlex
        import subprocess

        from hil_scripts.vm import netns_argv

        cmd = " ".join(shlex.quote(a) for a in [sys.executable, str(Path(__file__).resolve()),
                                                 *(argv if argv is not None else sys.argv[1:])])
        return subprocess.run(netns_argv(cmd), cwd=os.getcwd()).returncode
    try:
        res = run(args)
    except UserError as exc:                  # bad input: one line, status 2 (as nestrelay's errors)
        print(f"hil_run: error: {exc}", file=sys.stderr)
        return 2
    text = json.dumps(res, indent=2)
    write_atomic(Path(args.out) / "hil.json", text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
