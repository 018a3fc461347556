"""Fixed-step co-simulation of one feeder: the plant, the relays' C firmware, breakers and a CAN bus.

Per sample (960 Hz by default) the plant (emulator/plant/stepper.py) gives every relay its six int16
ADC codes; each relay runs the whole C firmware (``rfw_step``: front end, observation, policy,
section 4a's rules, counter machine) on them and on its breaker's position, which it reads as a bench
wires it (a binary input, in lockstep with the samples). Samples reach the relays the way a HIL
bench's analog outputs do, not over CAN: twelve bytes per relay per sample would not fit a classic
frame at 960 Hz, and no relay gets its CT and VT signals that way. CAN carries the protection
messages: a relay that trips sends sealed trip frames; its breaker opens ``breaker_op_cycles`` after
the first valid one (or fails to, as the scenario says) and reports its position; heartbeats and the
plant's fault marker serve monitoring and measurement.

Time: every frame goes through python-can (``virtual`` bus, or SocketCAN's vcan0) and through the bus
timing model (emulator/can/timing.py: frame length with stuffing at the bit rate, arbitration by
identifier), which gives each frame its simulated queueing, start and end instants. Between bus and
node events the firmware runs a block of samples in C (``rfw_run``), stopping at a trip. On the
virtual clock nothing waits; on the real-time clock each sample is paced to the wall clock.

A lockstep batch (``run_lockstep``) steps several feeders side by side: one plant stepper for their
episodes and every relay of them in one C block, each feeder with its own nodes, bus (python-can
channel) and bus clock, each episode run as it runs alone; the samples stop at the first event of any.

Episodes run one after the other on one continuous bus clock (``episode_gap_ms`` apart), so
freshness values keep rising; each episode's samples and noise are those ``nestrelay evaluate``
draws (one noise stream per episode), and it ends as the evaluation's does: ``settle_steps`` after
its fault was cleared, or at the horizon where there is nothing to clear.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from emulator.can.bus import BusKind, open_bus
from emulator.can.codec import BreakerStatus, Codec, FrameKind, Trip, check_relay_count
from emulator.can.secoc import KeyStore, Sealer, Verdict, Verifier
from emulator.can.timing import BusTimeline
from emulator.config import Clock, EmulatorConfig, EmulatorError
from emulator.inject import Inject, Injection, InjectKind, attack_injections, bernoulli, clip_codes
from emulator.nodes import BreakerNode, PlantNode, RelayNode
from emulator.plant.stepper import PlantStepper
from firmware.rfw import Firmware, RelayBlock, Tables


@dataclass(frozen=True)
class FeederSetup:
    """What the co-simulation needs of the feeder and the agents' timing (built by the caller from
    the plant and the config)."""

    names: tuple[str, ...]          # relays in section order (node index = position)
    parents: tuple[int, ...]        # each relay's upstream relay (-1: none)
    stepper: PlantStepper
    samples_per_cycle: int
    f_hz: float
    op_steps: int                   # breaker operating time in samples
    horizon_steps: int
    settle_steps: int

    @property
    def dt_s(self) -> float:
        return 1.0 / (self.samples_per_cycle * self.f_hz)


@dataclass
class EpisodeOutcome:
    """One episode as the emulator saw it (times in s on the bus clock; NaN: never)."""

    episode: int
    owner: int                      # relay whose primary zone holds the fault (-1: none or outside)
    fault_step: int                 # -1: no fault
    t0_s: float                     # time of sample 0
    t_inception_s: float            # onset of the fault: one sample before its first faulted sample
    trip_step: np.ndarray           # (R,) first trip sample of each relay's firmware (-1: none)
    backstop: np.ndarray            # (R,) bool the trip was the step backstop's
    trip_frame_s: np.ndarray        # (R,) end of the first trip frame on the bus
    open_s: np.ndarray              # (R,) instant the breaker opened
    status_open_s: np.ndarray       # (R,) end of the first status frame reporting it open
    stuck: np.ndarray               # (R,) bool the breaker fails this episode
    cleared_step: int               # plant: the step the fault was isolated (-1: not)
    cleared_by: int
    steps: int                      # samples run
    unauthorized: int               # breakers opened without a valid trip frame from their relay


@dataclass
class BusStats:
    frames: int = 0
    lost: int = 0
    corrupted: int = 0
    busy_s: float = 0.0
    latency_s: dict = field(default_factory=dict)       # frame kind -> [end - queue] of delivered frames

    def add(self, kind: str, tx) -> None:
        """Count one passage: a lost frame never reached the bus (no frame, no bus time); a corrupted
        one took its bus time but delivered nothing, so only delivered frames have a latency."""
        if tx.lost:
            self.lost += 1
            return
        self.frames += 1
        self.busy_s += tx.t_end_s - tx.t_start_s
        if tx.corrupted:
            self.corrupted += 1
            return
        self.latency_s.setdefault(kind, []).append(tx.t_end_s - tx.t_queue_s)


class FeederEmulator:
    """The nodes of one feeder on one bus. ``run(scen, ids, noise)`` runs the episodes one by one."""

    def __init__(self, setup: FeederSetup, tables: Sequence[Tables], cfg: EmulatorConfig, keys: KeyStore,
                 bus: BusKind = BusKind.VIRTUAL, channel: str | None = None, clock: Clock = Clock.VIRTUAL,
                 logger=None, timeline: BusTimeline | None = None, injections: Sequence[Injection] = (),
                 inject: Sequence[Inject] = (), seed: int = 0):
        self.setup, self.cfg, self.clock = setup, cfg, clock
        R = len(setup.names)
        if len(tables) != R:
            raise EmulatorError(f"{len(tables)} table sets for {R} relays")
        check_relay_count(R)
        self.codec = Codec.default()
        self.firmwares = [Firmware(t) for t in tables]
        self.inject = {i.kind: i.value for i in inject}
        hooks = {k: bernoulli(self.inject[k]) for k in (InjectKind.LOSS, InjectKind.CORRUPT) if k in self.inject}
        self.timeline = timeline or BusTimeline(cfg.bitrate, loss=hooks.get(InjectKind.LOSS),
                                                corrupt=hooks.get(InjectKind.CORRUPT), seed=seed)
        self.rng = np.random.default_rng(seed + 1)      # breaker-fail draws, the intruder's choices
        self.delay_s = float(self.inject.get(InjectKind.DELAY, 0.0)) / 1e3
        self.window_s = cfg.freshness_window_ms / 1e3
        children = [tuple(c for c in range(R) if setup.parents[c] == r) for r in range(R)]
        self.relays = [RelayNode(r, name, self.codec, Sealer(r, keys), cfg, self, children[r])
                       for r, name in enumerate(setup.names)]
        if InjectKind.SILENT in self.inject:
            self.relays[setup.names.index(self.inject[InjectKind.SILENT])].silent = True
        self.breakers = [BreakerNode(r, f"breaker_{name}", self.codec, Sealer(r, keys), Verifier(keys, self.window_s),
                                     setup.op_steps * setup.dt_s, cfg, self) for r, name in enumerate(setup.names)]
        self.plant_node = PlantNode(self.codec, self)
        # each frame goes to the nodes whose acceptance filter takes it
        self._listeners: dict[int, list] = {}
        for node in self.breakers + self.relays:
            for i in node.rx_ids:
                self._listeners.setdefault(i, []).append(node.on_frame)
        self._kind_of = {m.frame_id: self.codec.frame_kind(m.frame_id).value for m in self.codec.db.messages}
        self._trip_ids = {self.codec.frame_id(FrameKind.TRIP, r) for r in range(R)}
        self._secured_ids = self._trip_ids | {self.codec.frame_id(FrameKind.BRK_STATUS, r) for r in range(R)}
        self._trips_in_flight = 0
        self.monitor = Verifier(keys, self.window_s)      # the log's own check of every trip frame
        self.logger = logger
        self.injections = list(injections) + attack_injections(self, keys)
        self.last_valid_trip: dict[int, object] = {}     # relay -> the last valid trip frame seen (a replay's source)
        kind = BusKind(bus)
        if kind is BusKind.VIRTUAL and channel is None:
            channel = f"nestrelay-{id(self):x}"
        self.tx = open_bus(kind, channel)
        self.rx = open_bus(kind, channel)
        self.channel = channel
        self.stats = BusStats()
        self._heap: list = []
        self._seq = itertools.count()
        self._opening: list[int] = []
        self.t_s = 0.0                # the bus clock at the start of the next episode
        self._next_heartbeat_s = math.nan   # when the relays' next heartbeat is due (nan: none sent yet)
        self._outputs = (RelayBlock(self.firmwares), 0)   # the block that last ran the relays, their offset
        self.deadline_misses = 0

    def close(self) -> None:
        for b in (self.tx, self.rx):
            b.shutdown()

    # -------------------------------------------------------------------------------- runtime
    def send(self, sender: str, msg, t_s: float) -> None:
        self.timeline.queue(msg, t_s + self.delay_s, sender)
        if msg.arbitration_id in self._trip_ids:
            self._trips_in_flight += 1

    def at(self, t_s: float, fn: Callable[[float], None]) -> None:
        heapq.heappush(self._heap, (float(t_s), next(self._seq), fn))

    def breaker_opened(self, relay: int, t_s: float) -> None:
        self._opening.append(relay)
        ep = self._ep
        ep.open_s[relay] = t_s
        if not self._authorized[relay]:
            ep.unauthorized += 1

    # -------------------------------------------------------------------------------- the bus
    def _next_event_s(self) -> float:
        """The next instant the samples must stop at: a node timer, or the end of a frame while a trip
        frame is on its way (its breaker may act on it). Other frames are delivered in time order at
        the next stop: nothing a relay samples depends on them."""
        t_heap = self._heap[0][0] if self._heap else math.inf
        if self._trips_in_flight:
            t_bus = self.timeline.next_end()
            return min(math.inf if t_bus is None else t_bus, t_heap)
        return t_heap

    def _process_until(self, t_lim: float) -> None:
        """Every bus transmission and node timer due at or before ``t_lim``, in time order."""
        while True:
            t_bus = self.timeline.next_end()
            t_heap = self._heap[0][0] if self._heap else math.inf
            if t_bus is not None and t_bus <= t_heap and t_bus <= t_lim:
                for tx in self.timeline.run_until(t_bus):
                    self._deliver(tx)
            elif t_heap <= t_lim:
                t, _, fn = heapq.heappop(self._heap)
                fn(t)
            else:
                return

    def _deliver(self, tx) -> None:
        frame = tx.frame
        frame.timestamp = tx.t_end_s
        if frame.arbitration_id in self._trip_ids:
            self._trips_in_flight -= 1
        kind = self._kind_of.get(frame.arbitration_id)
        if kind is None:
            kind = self.codec.frame_kind(frame.arbitration_id).value   # MalformedFrame: not in the DBC
        self.stats.add(kind, tx)
        if not tx.delivered:
            return
        self.tx.send(frame)
        got = self.rx.recv(timeout=2.0)
        if got is None or got.arbitration_id != frame.arbitration_id or got.data != frame.data:
            raise EmulatorError(f"bus {self.channel}: frame 0x{frame.arbitration_id:03x} sent but not received")
        got.timestamp = tx.t_end_s if self.clock is Clock.VIRTUAL else got.timestamp
        if self.logger is not None:
            self.logger(got)
        self._observe(got, tx.t_end_s)
        for on_frame in self._listeners.get(got.arbitration_id, ()):
            on_frame(got, tx.t_end_s)

    def _observe(self, frame, t_s: float) -> None:
        """The monitor: trip frames it finds valid (the authority a breaker may act on), the first trip
        frame and the first 'open' status of each relay in this episode."""
        if frame.arbitration_id not in self._secured_ids:
            return
        verdict, msg = self.monitor.check_frame(frame, t_s)
        if verdict is not Verdict.OK:
            return
        ep = self._ep
        if isinstance(msg, Trip):
            self._authorized[msg.node] = True
            self.last_valid_trip[msg.node] = frame
            if math.isnan(ep.trip_frame_s[msg.node]):
                ep.trip_frame_s[msg.node] = t_s
        elif isinstance(msg, BreakerStatus) and msg.open and math.isnan(ep.status_open_s[msg.node]):
            ep.status_open_s[msg.node] = t_s

    # ------------------------------------------------------------------------------- episodes
    def run(self, scen, noise, ids: Sequence[int], progress: Callable[[int], None] | None = None
            ) -> list[EpisodeOutcome]:
        """Run episode ``b`` of ``scen`` (a Scenarios) with noise ``noise(b)`` (an EpisodeNoise of one
        stream) for each ``b`` in ``ids``; one outcome each."""
        out = []
        ids = list(ids)
        self.setup.stepper.presolve(scen.subset(np.array(ids)), ids)
        for b in ids:
            out.append(_lockstep([self], scen.subset(np.array([b])), noise(b), [int(b)])[0])
            if progress is not None:
                progress(1)
        return out

    def run_episode(self, scen1, noise, episode: int) -> EpisodeOutcome:
        """The one episode of ``scen1`` (a Scenarios of one) with ``noise`` (an EpisodeNoise of one)."""
        return _lockstep([self], scen1, noise, [int(episode)])[0]

    def _start(self, src: PlantStepper, i: int, scen1, episode: int) -> _Episode:
        """Episode ``episode`` on this feeder, as episode ``i`` of the stepper ``src`` (just reset):
        the relays prefilled, the nodes reset, the episode's markers, injections and heartbeats due."""
        st, R, dt = self.setup, len(self.setup.names), self.setup.dt_s
        t0 = self.t_s + st.samples_per_cycle * dt    # sample 0; the pre-fault cycle before it
        t = lambda n: t0 + n * dt                    # noqa: E731
        stuck = np.asarray(scen1.breaker_fail[0], dtype=bool)
        if InjectKind.BREAKER_FAIL in self.inject:
            stuck = stuck | (self.rng.random(R) < self.inject[InjectKind.BREAKER_FAIL])
        owner = int(scen1.owner[0])
        has_fault = bool(src.has_fault[i])
        f = int(src.fault_step[i])
        ep = EpisodeOutcome(
            episode=episode, owner=owner if has_fault else -1, fault_step=f if has_fault else -1, t0_s=t0,
            t_inception_s=t(f - 1) if has_fault else math.nan, trip_step=np.full(R, -1, dtype=np.int64),
            backstop=np.zeros(R, dtype=bool), trip_frame_s=np.full(R, math.nan), open_s=np.full(R, math.nan),
            status_open_s=np.full(R, math.nan), stuck=stuck, cleared_step=-1, cleared_by=-1, steps=0,
            unauthorized=0)
        self._ep = ep
        self._authorized = np.zeros(R, dtype=bool)
        self._heap.clear()
        self._opening.clear()
        for node in self.relays:
            node.reset()
        for r, node in enumerate(self.breakers):
            node.reset(stuck[r], t0)
        self.at(self.t_s, lambda tt: self.plant_node.fault_marker(tt, 0, -1, episode))   # the episode starts
        if has_fault:
            kind = int(scen1.faults.ftype[0])
            self.at(ep.t_inception_s, lambda tt: self.plant_node.fault_marker(tt, kind, ep.owner, episode))
        for inj in self.injections:
            if inj.episodes is None or episode in inj.episodes:
                self.at(t(inj.step), lambda tt, inj=inj: self._inject(inj, tt, ep))
        # heartbeats keep their period across episodes; one due in the gap or the pre-fault cycle goes
        # out after sample 0 (with its output)
        hb = self.cfg.heartbeat_ms / 1e3
        due = t0 + hb if math.isnan(self._next_heartbeat_s) else max(self._next_heartbeat_s, t0 + dt)
        self._next_heartbeat_s = due
        self.at(due, lambda tt: self._heartbeats(tt, hb, ep))
        full = not has_fault or owner < 0            # nothing to clear: run to the horizon
        return _Episode(self, i, ep, t0, st.horizon_steps - 1, full, np.ones(R, dtype=bool))

    def _finish(self, run: _Episode, src: PlantStepper, n: int) -> None:
        """The episode ended after ``n`` samples: frames still in flight reach the log; the next episode
        starts on an idle bus."""
        ep = run.ep
        ep.steps = n
        ep.cleared_step, ep.cleared_by = int(src.cleared_step[run.i]), int(src.cleared_by[run.i])
        t_end = run.t(n) + self.cfg.episode_gap_ms / 1e3
        self._heap.clear()
        self._process_until(t_end)
        while self.timeline.next_end() is not None:
            self._process_until(self.timeline.next_end())
        self.t_s = max(t_end, self.timeline.now_s)
        run.done = True

    def _inject(self, inj: Injection, t_s: float, ep: EpisodeOutcome) -> None:
        if ep is not self._ep:
            return
        made = inj.make(t_s, self)
        for frame, t in ([] if made is None else [(made, t_s)] if not isinstance(made, list) else made):
            self.send(inj.sender, frame, t)
        if inj.every_s:
            self.at(t_s + inj.every_s, lambda tt: self._inject(inj, tt, ep))

    def _block_output(self, r: int):
        """Relay ``r``'s firmware output of the last sample it ran (an ``rfw_output_t`` view:
        RelayBlock.raw_output)."""
        block, offset = self._outputs
        return block.raw_output(offset + r)

    def _heartbeats(self, t_s: float, period_s: float, ep: EpisodeOutcome) -> None:
        if ep is not self._ep:
            return
        for r, node in enumerate(self.relays):
            node.heartbeat(t_s, self._block_output(r))
        for w in [b.watch for b in self.breakers] + [w for node in self.relays for w in node.watches]:
            w.check(t_s)
        self._next_heartbeat_s = t_s + period_s
        self.at(self._next_heartbeat_s, lambda tt: self._heartbeats(tt, period_s, ep))


@dataclass(eq=False)
class _Episode:
    """One feeder's episode in a lockstep run: episode ``i`` of the plant stepper."""

    feeder: FeederEmulator
    i: int
    ep: EpisodeOutcome
    t0_s: float                     # the feeder's bus clock at sample 0
    last: int                       # the last sample to run (lowered once the fault is cleared)
    full: bool                      # nothing to clear: run to the horizon
    closed: np.ndarray              # (R,) the breakers as the relays read them
    done: bool = False

    def t(self, n: int) -> float:
        return self.t0_s + n * self.feeder.setup.dt_s


def run_lockstep(feeders: Sequence[FeederEmulator], scen, noise, ids: Sequence[int]) -> list[EpisodeOutcome]:
    """Episode ``ids[i]`` of ``scen`` (a Scenarios) on ``feeders[i]``, all stepped side by side with
    ``noise`` (an EpisodeNoise of the episodes ``ids``): one plant stepper for the batch, every feeder's
    relays in one C block, each feeder's frames on its own bus (python-can channel) and bus clock. Each
    episode runs as ``feeders[i].run(scen, one-stream noise, [ids[i]])`` would run it; the feeders
    share their FeederSetup (and so the stepper)."""
    ids = [int(b) for b in ids]
    if len(ids) != len(feeders):
        raise EmulatorError(f"run_lockstep: {len(ids)} episodes for {len(feeders)} feeders")
    sub = scen.subset(np.array(ids))
    feeders[0].setup.stepper.presolve(sub, ids)
    return _lockstep(list(feeders), sub, noise, ids)


def _lockstep(feeders: list[FeederEmulator], scen, noise, ids: list[int]) -> list[EpisodeOutcome]:
    """The sample loop of run_lockstep and FeederEmulator.run: between node and bus events every relay
    of the feeders still running steps in C over a block of samples, stopping where one trips."""
    st = feeders[0].setup
    if any(fe.setup is not st for fe in feeders):
        raise EmulatorError("lockstep feeders must share one FeederSetup")
    realtime = any(fe.clock is Clock.REALTIME for fe in feeders)
    if realtime and len(feeders) > 1:
        raise EmulatorError("the real-time clock paces one feeder, not a lockstep batch")
    src, R, dt = st.stepper, len(st.names), st.dt_s
    pre = src.reset(scen, noise, ids)
    for i, fe in enumerate(feeders):
        for r, fw in enumerate(fe.firmwares):
            fw.prefill(pre[i, r], 0)
    runs = [fe._start(src, i, scen.subset(np.array([i])), ids[i]) for i, fe in enumerate(feeders)]
    wall0 = time.perf_counter() - runs[0].t0_s if realtime else 0.0
    live, block = None, None
    n = 0
    while True:
        opening = np.zeros((len(runs), R), dtype=bool)
        for run in runs:
            if not run.done:
                fe = run.feeder
                fe._process_until(run.t(n))
                if fe._opening:
                    opening[run.i, fe._opening] = True
                    run.closed &= ~opening[run.i]
                    fe._opening.clear()
        if opening.any():
            src.end_step(n - 1, opening)
        m = None
        for run in runs:
            if run.done:
                continue
            if not run.full and src.cleared_step[run.i] >= 0:
                run.last = min(run.last, int(src.cleared_step[run.i]) + st.settle_steps)
            if n > run.last:
                run.feeder._finish(run, src, n)
                continue
            t_ev = run.feeder._next_event_s()     # the samples stop at the first sample at or after it
            m_run = run.last + 1 if math.isinf(t_ev) else min(
                run.last + 1, max(n + 1, math.ceil((t_ev - run.t0_s) / dt - 1e-9)))
            m = m_run if m is None else min(m, m_run)
        if m is None:
            break
        if realtime:
            m = n + 1
            lag = time.perf_counter() - (wall0 + runs[0].t(n))
            if lag < 0:
                time.sleep(-lag)
            elif lag > dt:
                runs[0].feeder.deadline_misses += 1
        now = [run for run in runs if not run.done]
        if live != now:                  # the relays of the feeders still running, in one block
            live = now
            block = RelayBlock([fw for run in live for fw in run.feeder.firmwares])
            for j, run in enumerate(live):
                run.feeder._outputs = (block, j * R)
        codes = src.codes(n, m)
        parts = []
        for run in live:
            c = codes[:, run.i]
            inject = run.feeder.inject
            if InjectKind.SATURATION in inject:
                c = clip_codes(c, inject[InjectKind.SATURATION])
            parts.append(c)
        k = block.run(parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1),
                      np.concatenate([run.closed for run in live]))
        s = n + k - 1
        tripped = block.trips()
        if tripped.any():
            for j in np.flatnonzero(tripped):
                run, r = live[j // R], int(j % R)
                ep = run.ep
                if ep.trip_step[r] < 0:
                    ep.trip_step[r] = s
                    ep.backstop[r] = bool(block.raw_output(int(j)).backstop)
                    run.feeder.relays[r].trip(run.t(s), ep.backstop[r])
            if s + 1 < m:
                src.rewind(s + 1)
        n = s + 1
    return [run.ep for run in runs]
