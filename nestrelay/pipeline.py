"""The pipeline stages the CLI runs: training (with checkpoints and learning curves) and policy loading.

Files are written atomically (temporary name, then rename), so an interrupted run leaves no
half-written artifact under its final name.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from export.common import write_atomic
from nestrelay.errors import UserError


def write_json(path: Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def policies_folder(arg: str) -> Path:
    """The ``--policies`` folder, or one error line if there is none."""
    folder = Path(arg)
    if not folder.is_dir():
        raise UserError(f"--policies: no such folder {folder}")
    return folder


def build_setup_or_fail(config):
    from emulator.plant.types import PlantError
    from trainer.setup import build_setup

    try:
        return build_setup(config)
    except (PlantError, ValueError) as exc:
        raise UserError(str(exc).splitlines()[0]) from None


def typed_section(config, name: str, build, values: dict | None = None):
    """A module's config dataclass from the ``[name]`` table (``build``: its from_dict/from_mapping);
    the module's own validation errors become one-line UserErrors naming the config file."""
    try:
        return build(config.section(name) if values is None else values)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{config.path}: {exc}") from None


def nested_config(config, plant=None):
    """The ``[nested]`` section; with ``plant``, its relay names and teacher settings checked against it."""
    from trainer.nested import NestedConfig, check_plant

    cfg = typed_section(config, "nested", NestedConfig.from_dict)
    if plant is not None:
        try:
            check_plant(plant, cfg)
        except ValueError as exc:
            raise UserError(f"{config.path}: {exc}") from None
    return cfg


def dqn_config(config):
    from trainer.dqn import DQNConfig

    return typed_section(config, "dqn", DQNConfig.from_mapping)


def save_policies(out: Path, plant, result, config) -> None:
    """One checkpoint pair (``policy_<relay>.pt`` + ``.json``) per relay at the top of ``out``."""
    from trainer.networks import save_checkpoint

    for relay, agent in result.agents.items():
        meta = {"relay": relay, "feeder_sha256": plant.feeder_hash, "observation": plant.observation_spec,
                "calibration": plant.relay_calibration(relay), "config": config.data,
                "config_sha256": config.sha256, "config_path": config.path, "seed": result.seed,
                "freeze_trained": config.data["nested"]["freeze_trained"],
                "stage": next(i for i, s in enumerate(result.stages) if relay in s),
                "episodes": len(result.curves[relay].reward)}
        save_checkpoint(out / f"policy_{relay}", agent.q, agent.normalizer, meta)


def load_policies(folder: Path, plant=None) -> dict:
    """``{relay: (net, normalizer, metadata)}`` from ``policy_*.pt`` checkpoints (hash-checked)."""
    from trainer.networks import load_checkpoint

    folder = Path(folder)
    stems = sorted(p.with_suffix("") for p in folder.glob("policy_*.pt"))
    if not stems:
        raise UserError(f"no policies (policy_<relay>.pt) in {folder}")
    out = {}
    for stem in stems:
        try:
            net, norm, meta = load_checkpoint(stem)
        except (ValueError, OSError, RuntimeError) as exc:
            raise UserError(f"cannot load {stem}.pt: {str(exc).splitlines()[0]}") from None
        if plant is not None and meta.get("feeder_sha256") != plant.feeder_hash:
            raise UserError(f"{stem}.pt was trained on another feeder (hash mismatch)")
        out[meta["relay"]] = (net, norm, meta)
    return out


def learning_curves(results: list, relays: list[str]) -> dict:
    """Mean and std over seeds of episodic reward and failure rate per relay (the paper's Fig. 3a-c)."""
    out = {}
    for relay in relays:
        rewards = np.array([r.curves[relay].reward for r in results], dtype=float)
        failed = np.array([r.curves[relay].failed for r in results], dtype=float)
        w = min(20, rewards.shape[1])
        kernel = np.ones(w) / w
        fail_ma = np.array([np.convolve(f, kernel, mode="valid") for f in failed])
        out[relay] = {
            "episodes": rewards.shape[1],
            "reward_mean": rewards.mean(0).round(3).tolist(), "reward_std": rewards.std(0).round(3).tolist(),
            "failure_rate_window": w,
            "failure_rate_mean": fail_ma.mean(0).round(4).tolist(),
            "failure_rate_std": fail_ma.std(0).round(4).tolist(),
            "episodes_to_converge": [r.curves[relay].episodes_to_converge() for r in results],
            "final_failure_rate": float(failed[:, -max(1, failed.shape[1] // 10):].mean()),
            "validation_failure_rate": [None if np.isnan(r.validation[relay]) else round(r.validation[relay], 4)
                                        for r in results],
            # per seed: [candidate, episode, failure rate] of every model-selection check
            "validation_history": [[[int(c), int(e), round(float(f), 4)]
                                    for c, e, f in r.validation_history.get(relay, [])] for r in results],
        }
    return out


def run_training(config, out: Path, seeds: int | None = None, progress: bool = True,
                 address: str | None = None) -> dict:
    """Nested training; policies of the first seed at the top of ``out``; curves of all seeds. More
    than one seed, or a Ray cluster's ``address``: the seeds run as Ray tasks (trainer/distributed.py),
    with the results of the serial runs."""
    import torch

    from trainer.nested import train_nested, train_seeds

    torch.set_num_threads(1)
    plant = build_setup_or_fail(config)
    ncfg = nested_config(config, plant)
    dqn = dqn_config(config)
    n_seeds = seeds or ncfg.seeds
    seed_list = [ncfg.seed + k for k in range(n_seeds)]
    if len(seed_list) > 1 or address is not None:
        results = train_seeds(config, seed_list, address)
    else:
        results = [train_nested(plant, dqn, ncfg, seed_list[0], progress=progress)]
    save_policies(out, plant, results[0], config)
    curves = learning_curves(results, plant.section.names)
    write_json(out / "learning_curves.json", {"seeds": seed_list, "config_sha256": config.sha256,
                                               "freeze_trained": ncfg.freeze_trained, "relays": curves})
    from nestrelay.report import plot_learning_curves
    from trainer.evaluate import feeder_end_relay

    end = feeder_end_relay(plant.section)   # the relay farthest downstream, and the relay above it
    plot_learning_curves(curves, out / "learning_curves.png", seed_list, (end, plant.section.relays[end].parent))
    training = {
        "wall_s": round(float(np.mean([r.wall_s for r in results])), 2),
        "wall_s_per_seed": [round(r.wall_s, 2) for r in results],
        "freeze_trained": ncfg.freeze_trained, "seeds": seed_list, "config": config.path,
        "config_sha256": config.sha256, "stages": results[0].stages,
        "relays": {r: {"episodes_to_converge": int(np.median(c["episodes_to_converge"])),
                       "episodes_to_converge_per_seed": c["episodes_to_converge"],
                       "final_failure_rate": round(c["final_failure_rate"], 4),
                       "validation_failure_rate": c["validation_failure_rate"][0]} for r, c in curves.items()},
    }
    write_json(out / "training.json", training)
    return training


def eval_config(config, episodes: int | None = None):
    from trainer.evaluate import EvalConfig

    d = config.section("evaluation")
    if episodes is not None:
        if episodes < 1:
            raise UserError(f"--episodes must be >= 1, got {episodes}")
        d["episodes_per_class"] = episodes
    return typed_section(config, "evaluation", EvalConfig.from_dict, d)


def baseline_config(config):
    from trainer.baselines import BaselineConfig

    return typed_section(config, "baselines", BaselineConfig.from_dict)


def run_evaluation(config, policies_dir: Path, out: Path, episodes: int | None = None, progress: bool = True,
                   int8_policies: dict | None = None, security_hours: float | None = None) -> dict:
    """Table V, response times, robustness and security for every method on identical episodes;
    writes the plots into ``out`` and returns the report sections."""
    import torch

    from nestrelay import report as rp
    from trainer import evaluate as ev

    torch.set_num_threads(1)
    plant = build_setup_or_fail(config)
    ecfg = eval_config(config, episodes)
    bcfg = baseline_config(config)
    seed = int(config.data["nested"]["seed"])
    loaded = load_policies(policies_dir, plant)
    study = ev.current_study(plant, ecfg.pdf_episodes, seed + 7)
    th_pick, th_delay = ev.threshold_settings(plant, study, bcfg)
    it_pick, it_td = ev.inverse_time_settings(plant, bcfg)
    banks = {"rl": ev.RLBank(plant, {r: (net, norm) for r, (net, norm, _) in loaded.items()})}
    if int8_policies:
        from nestrelay.export_stage import firmware_bank

        banks["rl_int8"] = firmware_bank(plant, int8_policies)
    banks["threshold"] = ev.ThresholdBank(plant, th_pick, th_delay)
    banks["inverse_time"] = ev.InverseTimeRelays(plant, it_pick, it_td, bcfg)
    kept = {}
    failure_rates = ev.failure_rates(plant, banks, ecfg, seed + 100, progress, keep=kept)
    response, samples = ev.response_times(plant, kept, list(banks))
    peak_pu = plant.calibration.i_peak_pu
    floor = ev.level_floor(plant, kept, max(ecfg.robustness_pct, default=0) / 100, peak_pu)
    robustness = ev.robustness(plant, banks, ecfg, seed + 200, progress=progress)
    hours = ecfg.security_hours if security_hours is None else security_hours
    security = ev.security(plant, banks, ecfg, seed + 300, hours, progress) if hours > 0 else {}
    names, cal = plant.section.names, plant.calibration
    backstop = np.flatnonzero(cal.bs_pu)   # the relays with a step backstop (section 4a)
    settings = {"threshold": {"pickup_a": dict(zip(names, np.round(th_pick, 3).tolist(), strict=True)),
                              "delay_steps": dict(zip(names, th_delay.tolist(), strict=True))},
                "inverse_time": {"pickup_a": dict(zip(names, np.round(it_pick, 3).tolist(), strict=True)),
                                 "time_dial": dict(zip(names, np.round(it_td, 4).tolist(), strict=True))},
                # the RL relays' overcurrent supervision (docs/relay_agent.md section 4a; 0: off)
                "rl": {"supervision_mult": plant.agent.supervision_mult,
                       "supervision_mult_relay": dict(plant.agent.supervision_mult_relay),
                       "reset_interlock_mult": plant.agent.reset_interlock_mult,
                       "reset_interlock_rel": plant.agent.reset_interlock_rel,
                       "reset_interlock_rise": plant.agent.reset_interlock_rise,
                       "reset_interlock_memory_cycles": plant.agent.reset_interlock_memory_cycles,
                       "reset_interlock_v_hold_pu": plant.agent.reset_interlock_v_hold_pu,
                       "reset_interlock_v_rise_pu": plant.agent.reset_interlock_v_rise_pu,
                       "backstop_rise": plant.agent.backstop_rise,
                       "backstop_drop": plant.agent.backstop_drop,
                       "backstop_memory_cycles": plant.agent.backstop_memory_cycles,
                       "backstop_a": {names[i]: round(float(cal.bs_pu[i] * cal.i_nom_a[i]), 3) for i in backstop},
                       "backstop_delay_cycles": {names[i]: round(int(cal.bs_delay_steps[i]) / plant.samples_per_cycle,
                                                                 3) for i in backstop},
                       "decline_reset_rel": {names[i]: round(float(cal.dr_rel[i]), 6)
                                             for i in np.flatnonzero(cal.dr_rel)},
                       "monotone_countdown": [names[i] for i in np.flatnonzero(cal.mc_on)],
                       "supervision_a": dict(zip(names, np.round(plant.calibration.sup_pu.astype(float)
                                                                 * plant.calibration.i_nom_a, 3).tolist(),
                                                 strict=True))}}
    pdf_summary = {r: {k: {"p5": round(float(np.percentile(v, 5)), 3), "median": round(float(np.median(v)), 3),
                           "p95": round(float(np.percentile(v, 95)), 3)} for k, v in d.items()}
                   for r, d in study.items()}
    out.mkdir(parents=True, exist_ok=True)
    rp.plot_current_pdfs(study, dict(zip(names, th_pick, strict=True)), out / "current_pdfs.png",
                         (ev.feeder_end_relay(plant.section), ev.most_upstream_relay(plant.section)))
    rp.plot_robustness(robustness, out / "robustness.png")
    rp.plot_response_histograms(samples, out / "response_times.png")
    horizon = ecfg.horizon_cycles
    return {"failure_rates": failure_rates, "level_floor": floor, "response_time_ms": response,
            "robustness": robustness, "security": security, "settings": settings, "current_study": pdf_summary,
            "meta": {"config": config.path, "config_sha256": config.sha256, "seed": seed,
                     "feeder_sha256": plant.feeder_hash, "horizon_cycles": horizon,
                     "horizon_ms": round(1000 * horizon / plant.f_hz, 1),
                     "freeze_trained": next(iter(loaded.values()))[2].get("freeze_trained"),
                     "policies": str(policies_dir), "episodes_per_class": ecfg.episodes_per_class},
            "plots": ["current_pdfs.png", "robustness.png", "response_times.png"]}


def int8_policies_for(policies_dir: Path) -> dict | None:
    """The int8 firmware policies of an export (``<policies>/export``) as callables, or None."""
    folder = Path(policies_dir) / "export"
    if not (folder / "manifest.json").exists():
        return None
    from nestrelay.export_stage import load_firmware_policies

    return load_firmware_policies(folder)
