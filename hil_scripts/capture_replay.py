"""Capture a bus to a candump log, or replay a log onto a bus (python-can's LogReader, MessageSync
and Logger), for HIL runs: record what a bench's nodes said, play it back to another set of nodes.

    .venv/bin/python hil_scripts/capture_replay.py capture --bus socketcan --channel vcan0 --out run.log --seconds 10
    .venv/bin/python hil_scripts/capture_replay.py replay run.log --bus socketcan --channel vcan0 [--fast]

``replay`` keeps the log's gaps between frames (``--fast``: none) and prints how many frames it sent.
A replayed log is a replay attack as far as the breakers are concerned: their freshness checks drop
its trip frames (``nestrelay emulate --inject replay`` counts them).
udp_multicast only inside a network namespace of its own (hil_scripts/run_in_netns.sh).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def capture(args) -> dict:
    import can

    from emulator.can.bus import BusKind, open_bus
    from emulator.can.errors import CanConfigError

    out = Path(args.out)
    if not 0 < args.seconds < math.inf:
        raise CanConfigError(f"--seconds must be a finite number > 0, got {args.seconds}")
    if out.suffix != ".log" or not out.parent.is_dir():
        raise CanConfigError(f"--out {out}: a .log file in an existing folder")
    bus = open_bus(BusKind.parse(args.bus), args.channel)
    partial = out.with_name(f".{out.stem}.partial.log")
    n = 0
    try:
        with can.Logger(str(partial)) as log:
            end = time.monotonic() + args.seconds
            while time.monotonic() < end:
                f = bus.recv(timeout=0.1)
                if f is not None:
                    log.on_message_received(f)
                    n += 1
        partial.replace(out)
    finally:
        bus.shutdown()
        partial.unlink(missing_ok=True)
    return {"captured": n, "log": args.out, "seconds": args.seconds}


def replay(args) -> dict:
    import can

    from emulator.can.bus import BusKind, open_bus
    from emulator.recorder import read_candump

    frames = read_candump(args.log)     # the whole log first: a bad line sends nothing
    bus = open_bus(BusKind.parse(args.bus), args.channel)
    n = 0
    try:
        for f in frames if args.fast else can.MessageSync(frames, timestamps=True):
            bus.send(can.Message(arbitration_id=f.arbitration_id, data=bytes(f.data),
                                 is_extended_id=f.is_extended_id))
            n += 1
    finally:
        bus.shutdown()
    return {"replayed": n, "log": args.log}


def main(argv=None) -> int:
    from emulator.can.errors import CanConfigError
    from nestrelay.cli import OneLineParser

    p = OneLineParser(prog="capture_replay", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("capture")
    c.add_argument("--out", required=True)
    c.add_argument("--seconds", type=float, default=10.0)
    r = sub.add_parser("replay")
    r.add_argument("log")
    r.add_argument("--fast", action="store_true", help="no gaps between frames")
    for q in (c, r):
        q.add_argument("--bus", default="socketcan", choices=("socketcan", "udp_multicast", "virtual"))
        q.add_argument("--channel", default=None)
    args = p.parse_args(argv)
    try:
        result = capture(args) if args.what == "capture" else replay(args)
    except CanConfigError as exc:        # bad input: one line, status 2 (as nestrelay's errors)
        print(f"capture_replay {args.what}: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
