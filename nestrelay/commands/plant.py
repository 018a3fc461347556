"""`nestrelay plant fault`: solve one network state of the feeder and print each relay's phasors;
`nestrelay plant diagram --out FILE.png`: draw the feeder's one-line diagram with its relays and zones.

    nestrelay plant fault --bus 838 --type BG --rf 10 --load-scale 1.0 --json
    nestrelay plant fault --at-line L30 --fraction 0.5 --type ABC --rf 0
    nestrelay plant fault --type none --open R4,R5
    nestrelay plant diagram --out docs/feeder.png

Output: {"relays": {"R1": {"i_a": [...], "v_v": [...]}, ...}}: each relay's line phase current
magnitudes (A) and its bus's phase-to-neutral voltage magnitudes (V), in the line's phase order.
All loads run at ``--load-scale`` times nominal; the regulator taps are the tap table's at that level
(``taps`` in the output, one step per regulator unit).
"""

from __future__ import annotations

import json
import math

from nestrelay.config import load_config
from nestrelay.errors import UserError


def add_arguments(parser):
    parser.add_argument("action", choices=["fault", "diagram"],
                        help="fault: solve one network state; diagram: draw the one-line diagram into --out (PNG)")
    parser.add_argument("--bus", default=None, help="faulted bus")
    parser.add_argument("--at-line", default=None, help="faulted line (with --fraction)")
    parser.add_argument("--fraction", type=float, default=None,
                        help="fault position along --at-line from its sending bus, in (0, 1)")
    from emulator.plant.types import FaultType

    names = " ".join(t.name for t in FaultType if t is not FaultType.NONE)
    parser.add_argument("--type", dest="ftype", default="ABC",
                        help=f"fault type: {names} (ABC ungrounded: each phase through Rf to a "
                             f"floating star point; ABCG grounded), or none")
    parser.add_argument("--rf", type=float, default=0.0, help="fault resistance in ohm (default 0)")
    parser.add_argument("--load-scale", type=float, default=1.0, help="system load level (default 1.0)")
    parser.add_argument("--open", default="", help="comma-separated relays whose breakers are open")


def _read_config(path) -> tuple[str, dict[str, str]]:
    """The feeder and relay lines of a config (nestrelay.config: schema-checked, paper defaults)."""
    from emulator.feeders import feeder_path
    from emulator.plant.types import PlantError

    cfg = load_config(path)
    feeder = cfg.section("feeder")
    try:
        return str(feeder_path(feeder["dss"])), dict(feeder["relay_lines"])
    except PlantError as exc:
        raise UserError(f"{cfg.path}: feeder.dss: {exc}") from None


def solve_fault(args) -> dict:
    from emulator.plant.feeder import Feeder
    from emulator.plant.solver import PlantSolver
    from emulator.plant.types import FaultPoint, FaultType, PlantError

    dss, relay_lines = _read_config(getattr(args, "config", None))
    try:
        ftype = FaultType.parse(args.ftype)
        if not math.isfinite(args.load_scale) or args.load_scale < 0:
            raise UserError(f"--load-scale must be a finite number >= 0, got {args.load_scale}")
        if not math.isfinite(args.rf) or args.rf < 0:
            raise UserError(f"--rf must be a fault resistance >= 0 ohm, got {args.rf}")
        if ftype is not FaultType.NONE:
            if (args.bus is None) == (args.at_line is None):
                raise UserError("give exactly one of --bus or --at-line for a fault")
            if args.at_line is not None and args.fraction is None:
                raise UserError("--at-line needs --fraction")
        if args.bus is None and args.fraction is not None and args.at_line is None:
            raise UserError("--fraction needs --at-line")
        feeder = Feeder.from_dss(dss)
        solver = PlantSolver(feeder, relay_lines)
        opened = [r.strip() for r in args.open.split(",") if r.strip()]
        for r in opened:
            if r not in solver.relays:
                raise UserError(f"--open: unknown relay {r!r} (relays: {', '.join(solver.relays)})")
        for flag, value, find in (("--bus", args.bus, feeder.bus), ("--at-line", args.at_line, feeder.line)):
            if value is not None:
                try:
                    find(value)
                except PlantError as exc:
                    raise UserError(f"{flag}: {exc} in {feeder.path}") from None
        point = None
        if ftype is not FaultType.NONE:
            point = (FaultPoint(bus=args.bus) if args.bus is not None
                     else FaultPoint(line=args.at_line, fraction=float(args.fraction)))
        faults = solver.fault_batch([point], [ftype], [args.rf])
        import numpy as np

        om = np.array([[r in opened for r in solver.relays]])
        mult = np.full((1, len(feeder.loads)), float(args.load_scale))
        out = solver.solve(mult, [float(args.load_scale)], faults, om)
    except PlantError as exc:
        raise UserError(str(exc)) from None
    relays = {}
    for ri, r in enumerate(solver.relays):
        line = feeder.lines[solver.relay_lines[ri]]
        slots = [p - 1 for p in line.phases]
        relays[r] = {
            "line": line.name, "bus": line.bus1, "phases": "".join("ABC"[s] for s in slots),
            "open": r in opened,
            "i_a": [round(float(abs(out.i_a[0, ri, s])), 4) for s in slots],
            "v_v": [round(float(abs(out.v_v[0, ri, s])), 2) for s in slots],
        }
    fault = None
    if point is not None:
        fault = {"type": ftype.name, "rf_ohm": args.rf,
                 **({"bus": feeder.bus(args.bus).name} if args.bus is not None
                    else {"line": feeder.line(args.at_line).name, "fraction": args.fraction})}
    return {"feeder": str(feeder.path), "load_scale": args.load_scale,
            "taps": list(feeder.taps_for(args.load_scale)), "fault": fault, "relays": relays}


def relay_tree(section) -> str:
    """The relay tree in one line, e.g. ``R3 -> R2 -> {R1, R4 -> R5}``."""
    def sub(r: str) -> str:
        kids = section.relays[r].children
        if not kids:
            return r
        inner = ", ".join(sub(k) for k in kids)
        return f"{r} -> {inner if len(kids) == 1 else '{' + inner + '}'}"

    return ", ".join(sub(r) for r in section.names if section.relays[r].parent is None)


def draw_diagram(args) -> str:
    """Write the one-line diagram of the config's feeder and relays to ``--out``; returns the path."""
    from emulator.plant.feeder import Feeder
    from emulator.plant.section import derive_section
    from emulator.plant.types import PlantError
    from export.common import write_atomic
    from nestrelay.diagram import one_line_png

    if not args.out or not args.out.endswith(".png"):
        raise UserError("plant diagram needs --out FILE.png")
    dss, relay_lines = _read_config(getattr(args, "config", None))
    try:
        feeder = Feeder.from_dss(dss)
        section = derive_section(feeder.branches, feeder.source_bus, relay_lines,
                                 {b.name: b.phases for b in feeder.buses})
    except PlantError as exc:
        raise UserError(str(exc).splitlines()[0]) from None
    title = (f"{feeder.path.parent.name} ({len(feeder.buses)} buses): relays {', '.join(section.names)} "
             f"on their lines' sending ends, each primary zone in its colour; relay tree {relay_tree(section)}")
    write_atomic(args.out, one_line_png(section, title))
    return args.out


def run(args):
    if args.action == "diagram":
        path = draw_diagram(args)
        if args.json:
            print(json.dumps({"diagram": path}))
        else:
            print(f"one-line diagram in {path}")
        return 0
    if args.action != "fault":
        raise UserError(f"unknown plant action {args.action!r}")
    result = solve_fault(args)
    if getattr(args, "json", False):
        print(json.dumps(result))
        return 0
    f = result["fault"]
    what = "no fault" if f is None else (f"{f['type']} fault, Rf {f['rf_ohm']} ohm, at "
                                         + (f"bus {f['bus']}" if "bus" in f
                                            else f"{f['fraction']} along {f['line']}"))
    print(f"{what}; load scale {result['load_scale']}; taps {result['taps']}")
    for r, d in result["relays"].items():
        state = " (open)" if d["open"] else ""
        cur = ", ".join(f"{x:.2f}" for x in d["i_a"])
        vol = ", ".join(f"{x:.0f}" for x in d["v_v"])
        print(f"  {r} {d['line']} at {d['bus']} {d['phases']}{state}: I [{cur}] A, V [{vol}] V")
    return 0
