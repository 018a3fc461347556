"""`nestrelay demo`: the main job, on configs/demo.toml (the product relays, evaluated at a demo's size)
unless --config names another.

Nested training, export of every policy to int8 ONNX and C tables with the firmware built and
parity-checked, evaluation of RL (float and int8 firmware) against both baselines, the int8 firmware
on a virtual CAN bus (the emulator, ``[emulator] demo_episodes`` per class), a short fault and attack
injection campaign on it (``[emulator] demo_inject``, ``demo_inject_episodes`` per fault class each),
and the report (`report.json`, `report.md`, PNG plots) in `runs/demo/` (or --out).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from nestrelay.config import DEMO_CONFIG, load_config


def add_arguments(parser):
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args):
    from nestrelay.commands.emulate import summary_lines
    from nestrelay.emulation import (
        config_relays,
        emulator_config,
        load_policies_for_emulation,
        parse_injections,
        run_campaign,
        run_emulation,
    )
    from nestrelay.export_stage import load_firmware_policies, run_export
    from nestrelay.pipeline import compare_rows, run_evaluation, run_training, write_atomic, write_json
    from nestrelay.report import markdown
    from trainer.evaluate import CLASSES

    config = load_config(args.config or DEMO_CONFIG, args.seed)
    out = Path(args.out or "runs/demo")
    progress = not args.no_progress
    t0 = time.perf_counter()
    print(f"[demo] config {config.path}, seed {config.data['nested']['seed']}, output {out}")
    ecfg = emulator_config(config)
    parse_injections(ecfg.demo_inject, config_relays(config),
                     f"{config.path}: [emulator] demo_inject")     # a bad entry fails now, not after training
    compare = compare_rows(config, [], list(CLASSES))                     # so does a bad [report] compare file
    print("[demo] 1/5 nested training")
    training = run_training(config, out, progress=progress)
    print(f"[demo]     done in {training['wall_s']} s")
    print("[demo] 2/5 export (ONNX, int8 QDQ, C tables) and firmware build")
    export = run_export(config, out, out / "export", progress=progress)
    print("[demo] 3/5 evaluation against the threshold and inverse-time baselines")
    evaluation = run_evaluation(config, out, out, progress=progress,
                                int8_policies=load_firmware_policies(out / "export"), workers=os.cpu_count() or 1)
    print(f"[demo] 4/5 the int8 firmware on a virtual CAN bus ({ecfg.demo_episodes} episodes per class)")
    loaded = load_policies_for_emulation(config, out)
    emulator = run_emulation(config, out, out, episodes=ecfg.demo_episodes, log_path=out / "can.log",
                             progress=progress, loaded=loaded)
    print("\n".join(f"[demo]     {line.strip()}" for line in summary_lines(emulator)))
    print(f"[demo] 5/5 fault and attack injection: {len(ecfg.demo_inject)} runs of {ecfg.demo_inject_episodes} "
          "episodes per fault class")
    t_campaign = time.perf_counter()
    campaign = run_campaign(config, out, out, ecfg.demo_inject, ecfg.demo_inject_episodes, progress, loaded)
    campaign["wall_s"] = round(time.perf_counter() - t_campaign, 1)
    print(f"[demo]     done in {campaign['wall_s']} s")
    report = {**{k: evaluation[k] for k in ("failure_rates", "response_time_ms", "robustness", "security")},
              "training": training, "export": export, "settings": evaluation["settings"],
              "current_study": evaluation["current_study"], "meta": evaluation["meta"], "emulator": emulator,
              "injection_campaign": campaign,
              "plots": ["learning_curves.png", *evaluation["plots"], *emulator["plots"]],
              "wall_s": round(time.perf_counter() - t0, 1)}
    if compare:
        report["compare"] = compare
    if (out / "bench.json").exists():   # `nestrelay bench --out` into this folder before
        report["bench"] = json.loads((out / "bench.json").read_text())
    write_json(out / "report.json", report)
    md = markdown(report)
    write_atomic(out / "report.md", md)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(md)
        print(f"[demo] report in {out / 'report.md'} and {out / 'report.json'} ({report['wall_s']} s)")
    return 0
