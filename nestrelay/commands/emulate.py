"""`nestrelay emulate --policies runs/x --episodes 200 --bus virtual --clock virtual --log run.log --json`:
the exported int8 firmware of every relay with breakers on a CAN bus (emulator/cosim.py).

Runs Table V's episodes of the chosen classes (the draw ``nestrelay evaluate`` makes with the same
config, seed and episodes) and compares every relay's trip sample with ``evaluate``'s ``rl_int8``.
Writes ``emulation.json`` (and the key file if none is given) into ``--out`` (default:
``<policies>/emulation``); ``--log`` writes the bus as a candump log."""

from __future__ import annotations

import json
from pathlib import Path

from nestrelay.errors import UserError

CLASSES = ("local_fault", "backup", "remote_fault", "no_fault")


def add_arguments(parser):
    parser.add_argument("--policies", required=True, help="folder with the policies and their export/")
    parser.add_argument("--class", dest="cls", action="append", default=None, choices=(*CLASSES, "all"),
                        help="Table V class to run (repeatable; default: all)")
    parser.add_argument("--episodes", type=int, default=200, help="episodes per class (default: 200)")
    parser.add_argument("--bus", default="virtual", choices=("virtual", "socketcan", "udp_multicast"),
                        help="python-can interface (default: virtual)")
    parser.add_argument("--channel", default=None, help="bus channel, e.g. vcan0 for socketcan")
    parser.add_argument("--clock", default="virtual", choices=("virtual", "realtime"),
                        help="virtual: as fast as it runs; realtime: paced to the wall clock")
    parser.add_argument("--log", default=None, help="write every frame as a candump .log file")
    parser.add_argument("--keys", default=None, help="per-node key file (default: <out>/keys.toml, made once)")
    parser.add_argument("--inject", action="append", default=[], metavar="KIND[=VALUE]",
                        help="a fault or attack (repeatable): loss=P, corrupt=P, breaker-fail=P, silent=RELAY, "
                             "noise=PU, saturation=FRACTION, delay=MS, forge, replay, stale, flood, masquerade")
    parser.add_argument("--no-progress", action="store_true")


def summary_lines(e: dict) -> list[str]:
    """The emulator section in a few lines (the CLI and the demo print them)."""
    rt = e["response_time_ms"]

    def ms(d):
        return "no trip" if not d["n"] else f"median {d['median']} ms, p95 {d['p95']}, max {d['max']} (n {d['n']})"

    a, inj = e["agreement"], e["injected"]
    agree = (f"  agreement with evaluate's rl_int8: {a['episodes_equal']} / {a['episodes_compared']} episodes"
             if a else f"  injected: {', '.join(inj['kinds'])} (no comparison with evaluate); clearing time "
                       f"{ms(inj['clearing_time_ms'])}; silent relays noticed {inj['silent_detected']}, missed "
                       f"heartbeats {inj['missed_heartbeats']}"
                       + (f"; trip frames' wait for the bus {ms(inj['trip_frame_delay_ms'])}"
                          if "trip_frame_delay_ms" in inj else ""))
    return [f"emulator: {e['episodes']} episodes on the {e['bus']} bus ({e['clock']} clock), "
            f"realtime factor {e['realtime_factor']}",
            f"  faults {e['faults']}: cleared {e['faults_cleared']} (primary {e['cleared_primary']}, backup "
            f"{e['cleared_backup']}), uncleared {e['uncleared']}, beyond protection {e['faults_beyond_protection']}; "
            f"spurious trips {e['spurious_trips']}, unauthorized breaker operations "
            f"{e['unauthorized_breaker_operations']}",
            agree,
            f"  primary: trip frame {ms(rt['primary'])}; breaker open {ms(rt['primary']['to_breaker_open'])}",
            f"  backup:  trip frame {ms(rt['backup'])}; breaker open {ms(rt['backup']['to_breaker_open'])}",
            f"  CAN: {e['can']['frames']} frames, bus load {100 * (e['can']['bus_load'] or 0):.2f}%, "
            f"rejected {e['can']['rejected']}"]


def run(args):
    from nestrelay.config import load_config
    from nestrelay.emulation import run_emulation
    from nestrelay.pipeline import policies_folder, staged_output, write_json

    config = load_config(args.config, args.seed)
    policies = policies_folder(args.policies)
    if args.bus == "socketcan" and not args.channel:
        raise UserError("--bus socketcan needs --channel (e.g. vcan0)")
    out = Path(args.out or policies / "emulation")
    classes = CLASSES if not args.cls or "all" in args.cls else tuple(dict.fromkeys(args.cls))
    made_keys = out / "keys.toml"       # the key file of an earlier run into --out, else made by this one
    keys = Path(args.keys) if args.keys else made_keys if made_keys.exists() else None
    with staged_output(out) as tmp:
        result = run_emulation(config, policies, tmp, classes, args.episodes, args.bus, args.channel, args.clock,
                               Path(args.log) if args.log else None, keys, not args.no_progress,
                               inject=tuple(args.inject))
        if keys is None:
            result["keys"] = str(made_keys)
        write_json(tmp / "emulation.json", {"emulator": result})
    if args.json:
        print(json.dumps({"emulator": result}, indent=2))
    else:
        print("\n".join(summary_lines(result)))
    return 0
