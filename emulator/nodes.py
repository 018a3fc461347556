"""The nodes on the bus: relays, breakers, the plant's fault marker and a monitor.

A node reacts to frames (``on_frame``) and to its own timers through a ``Runtime`` (``send`` a
frame at a time, call a function ``at`` a time, and ``breaker_opened`` for the plant). The
emulator's co-simulation (emulator/cosim.py) is one runtime, on a virtual or paced clock; a HIL
process (hil_scripts/hil_run.py) is another. Frames are python-can messages encoded with the DBC
(emulator/can/codec.py); trip and breaker-status frames are sealed and verified in the manner of
AUTOSAR SecOC (emulator/can/secoc.py).

Protection never depends on the bus: a relay decides from its own samples and trips its own breaker
through a trip frame; the breaker opens only on a valid trip frame from its own relay. Heartbeats
and status frames serve monitoring and the log.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import can

from emulator.can.codec import NO_OWNER, BreakerStatus, Codec, FaultMarker, FrameKind, Heartbeat, Trip
from emulator.can.secoc import Sealer, Verdict, Verifier
from emulator.config import EmulatorConfig


class Runtime(Protocol):
    def send(self, sender: str, msg: can.Message, t_s: float) -> None: ...
    def at(self, t_s: float, fn: Callable[[float], None]) -> None: ...
    def breaker_opened(self, relay: int, t_s: float) -> None: ...


HEARTBEAT_GRACE = 0.5        # periods a heartbeat may be late (bus latency, a HIL process's jitter) before it is missed


class HeartbeatWatch:
    """Notices a relay gone silent: no heartbeat for ``timeout`` periods (``detected``: counted once
    per silence); ``missed`` counts every heartbeat more than ``HEARTBEAT_GRACE`` periods overdue.
    It watches from ``t_s`` on, across episodes: the devices stay powered between test episodes, so a
    relay silent for several short episodes is noticed once its silence outlasts the timeout."""

    def __init__(self, hb_id: int, period_s: float, timeout: int, t_s: float = 0.0):
        self.hb_id, self.period_s, self.limit_s = hb_id, period_s, period_s * timeout
        self.detected = 0
        self.missed = 0
        self.last_s, self.silent, self._counted = t_s, False, 0

    def seen(self, frame: can.Message, t_s: float) -> None:
        if frame.arbitration_id == self.hb_id:
            self.last_s, self.silent, self._counted = t_s, False, 0

    def check(self, t_s: float) -> None:
        overdue = int((t_s - self.last_s) / self.period_s - HEARTBEAT_GRACE)
        if overdue > self._counted:
            self.missed += overdue - self._counted
            self._counted = overdue
        if not self.silent and t_s - self.last_s > self.limit_s:
            self.silent = True
            self.detected += 1


class RelayNode:
    """Relay ``index`` (section order): on its firmware's trip it sends a burst of sealed trip frames,
    then one every ``trip_repeat_ms`` while tripped; a heartbeat every ``heartbeat_ms`` with its
    counter, state and rule flags (from the firmware's last output)."""

    def __init__(self, index: int, name: str, codec: Codec, sealer: Sealer, cfg: EmulatorConfig, rt: Runtime,
                 children: tuple[int, ...] = ()):
        self.index, self.name, self.codec, self.sealer, self.cfg, self.rt = index, name, codec, sealer, cfg, rt
        self.alive = 0
        self.silent = False          # a failed node sends nothing (fault injection)
        self._episode = 0
        # the relays downstream, watched by their heartbeats
        self.watches = [HeartbeatWatch(codec.frame_id(FrameKind.HEARTBEAT, c), cfg.heartbeat_ms / 1e3,
                                       cfg.heartbeat_timeout) for c in children]

    @property
    def rx_ids(self) -> frozenset[int]:
        """The identifiers ``on_frame`` acts on (its acceptance filter): its children's heartbeats."""
        return frozenset(w.hb_id for w in self.watches)

    def reset(self) -> None:
        self._episode += 1           # timers of the previous episode fall silent
        self.tripped = False
        self.backstop = False

    def on_frame(self, frame: can.Message, t_s: float) -> None:
        for w in self.watches:
            w.seen(frame, t_s)

    def trip(self, t_s: float, backstop: bool) -> None:
        """The firmware issued its trip at ``t_s``."""
        self.tripped, self.backstop = True, bool(backstop)
        ep = self._episode
        self._send_trip(t_s)
        gap = self.cfg.trip_burst_gap_ms / 1e3
        for k in range(1, int(self.cfg.trip_burst)):
            self.rt.at(t_s + k * gap, lambda t, ep=ep: self._send_trip(t) if ep == self._episode else None)
        first_repeat = t_s + (int(self.cfg.trip_burst) - 1) * gap + self.cfg.trip_repeat_ms / 1e3
        self.rt.at(first_repeat, lambda t, ep=ep: self._repeat(t, ep))

    def _repeat(self, t_s: float, ep: int) -> None:
        if ep != self._episode or not self.tripped:
            return
        self._send_trip(t_s)
        self.rt.at(t_s + self.cfg.trip_repeat_ms / 1e3, lambda t: self._repeat(t, ep))

    def _send_trip(self, t_s: float) -> None:
        if self.silent:
            return
        msg = self.sealer.seal(Trip(node=self.index, backstop=self.backstop, fv=0, mac=0), t_s)
        self.rt.send(self.name, self.codec.encode(msg), t_s)

    def heartbeat(self, t_s: float, out) -> None:
        """Send the heartbeat with the firmware's last output ``out`` (a firmware.rfw.StepOutput, or the
        ``rfw_output_t`` it is made from)."""
        if self.silent:
            return
        self.alive = (self.alive + 1) & 0xFF
        hb = Heartbeat(node=self.index, counter=int(out.counter), active=int(out.counter) > 0,
                       tripped=bool(out.tripped), supervised=bool(out.supervised),
                       interlocked=bool(out.interlocked), held=bool(out.held), backstop=bool(out.backstop),
                       declined=bool(out.declined), kept=bool(out.kept), alive=self.alive)
        self.rt.send(self.name, self.codec.encode(hb), t_s)


class BreakerNode:
    """Breaker ``index``: opens ``op_time_s`` after the first valid trip frame from its own relay, or,
    if it is stuck this episode, reports itself failed then; sends its sealed status on every change
    and every ``status_period_ms``. Every other trip frame for it (forged, replayed, stale,
    malformed) is dropped and counted."""

    def __init__(self, index: int, name: str, codec: Codec, sealer: Sealer, verifier: Verifier,
                 op_time_s: float, cfg: EmulatorConfig, rt: Runtime):
        self.index, self.name, self.codec, self.sealer, self.verifier = index, name, codec, sealer, verifier
        self.op_time_s, self.cfg, self.rt = float(op_time_s), cfg, rt
        self.trip_id = codec.frame_id(FrameKind.TRIP, index)
        self.watch = HeartbeatWatch(codec.frame_id(FrameKind.HEARTBEAT, index), cfg.heartbeat_ms / 1e3,
                                    cfg.heartbeat_timeout)   # its relay, by its heartbeats
        self._episode = 0

    @property
    def rx_ids(self) -> frozenset[int]:
        """The identifiers ``on_frame`` acts on (its acceptance filter): its relay's trips and heartbeats."""
        return frozenset((self.trip_id, self.watch.hb_id))

    def reset(self, stuck: bool, t_s: float) -> None:
        """A closed breaker for a new episode starting at ``t_s`` (``stuck``: it will not open)."""
        self._episode += 1
        self.stuck = bool(stuck)
        self.open = False
        self.failed = False
        self.commanded_at = None     # time of the valid trip frame that commanded it
        self.opened_at = None
        ep = self._episode
        self.rt.at(t_s, lambda t: self._periodic(t, ep))

    def _periodic(self, t_s: float, ep: int) -> None:
        if ep != self._episode:
            return
        self._send_status(t_s)
        self.rt.at(t_s + self.cfg.status_period_ms / 1e3, lambda t: self._periodic(t, ep))

    def _send_status(self, t_s: float) -> None:
        msg = self.sealer.seal(BreakerStatus(node=self.index, open=self.open, failed=self.failed, fv=0, mac=0), t_s)
        self.rt.send(self.name, self.codec.encode(msg), t_s)

    @property
    def rejected(self) -> dict:
        """Trip frames for this breaker dropped, by kind (mac, replay, stale, malformed)."""
        return self.verifier.rejected

    def on_frame(self, frame: can.Message, t_s: float) -> None:
        self.watch.seen(frame, t_s)
        if frame.arbitration_id != self.trip_id:
            return                   # not a trip for this breaker
        verdict, _ = self.verifier.check_frame(frame, t_s)
        if verdict is not Verdict.OK:
            return
        if self.commanded_at is not None:
            return                   # repeats of a trip already obeyed
        self.commanded_at = t_s
        ep = self._episode
        self.rt.at(t_s + self.op_time_s, lambda t: self._operate(t, ep))

    def _operate(self, t_s: float, ep: int) -> None:
        if ep != self._episode:
            return
        if self.stuck:
            self.failed = True
        else:
            self.open, self.opened_at = True, t_s
            self.rt.breaker_opened(self.index, t_s)
        self._send_status(t_s)


class PlantNode:
    """The plant's marker at fault inception (measurement only: no relay reads it)."""

    def __init__(self, codec: Codec, rt: Runtime, name: str = "plant"):
        self.codec, self.rt, self.name = codec, rt, name

    def fault_marker(self, t_s: float, fault_type: int, owner: int, episode: int) -> None:
        """The marker at ``t_s``: fault type 0 marks the episode's start; ``owner`` -1: none."""
        msg = FaultMarker(fault_type=int(fault_type), t_us=int(round(t_s * 1e6)), episode=int(episode) & 0xFFFF,
                          owner=NO_OWNER if owner < 0 else int(owner))
        self.rt.send(self.name, self.codec.encode(msg), t_s)
