"""The pipeline stages the CLI runs: training (with checkpoints and learning curves) and policy loading.

Files are written atomically (temporary name, then rename), so an interrupted run leaves no
half-written artifact under its final name; a command's whole output folder is staged
(``staged_output``), so a run that fails leaves nothing in it.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from export.common import write_atomic
from nestrelay.errors import UserError
from trainer.distributed import ray_session


def write_json(path: Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


@contextmanager
def staged_output(out: Path) -> Iterator[Path]:
    """A fresh hidden folder beside ``out`` for a run to write into: when the run succeeds its entries
    are moved into ``out`` (renamed: ``out`` itself if it did not exist), when it fails (any
    exception) the folder is removed, so ``out`` and the folders above it are as they were."""
    out = Path(out)
    base = out.parent
    while not base.is_dir():           # the nearest existing folder above: nothing is created above it
        if base.exists() or base == base.parent:
            raise UserError(f"--out: {base} is not a folder")
        base = base.parent
    if out.exists() and not out.is_dir():
        raise UserError(f"--out: {out} is not a folder")
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=base))
    except OSError as exc:
        raise UserError(f"--out: cannot write in {base} ({exc.strerror})") from None
    try:
        yield tmp
        out.parent.mkdir(parents=True, exist_ok=True)
        if not out.exists():
            tmp.rename(out)
            return
        for entry in tmp.iterdir():
            target = out / entry.name
            if entry.is_dir() and target.is_dir():
                shutil.rmtree(target)
            os.replace(entry, target)
        tmp.rmdir()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def policies_folder(arg: str) -> Path:
    """The ``--policies`` folder, or one error line if there is none."""
    folder = Path(arg)
    if not folder.is_dir():
        raise UserError(f"--policies: no such folder {folder}")
    return folder


def compare_row(path: str | Path, classes, what: str = "--compare") -> dict:
    """A results-table row of another run's learned relays (float, method ``rl``) from its Table V file:
    ``nestrelay diagnose --table --out DIR``'s table.json or ``nestrelay evaluate``'s evaluation.json.
    ``classes``: the classes the row must have; ``what``: where the file was named, for the error line
    (one line naming the file if it is not such a file). A file's ``command`` and ``commit`` (a recorded
    run's, docs/results/) are carried to the row."""
    file = Path(path)
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise UserError(f"{what} {file}: cannot read it as JSON ({type(exc).__name__})") from None
    evaluation = isinstance(data, dict) and "meta" in data   # evaluation.json; else diagnose's table.json
    meta = data["meta"] if evaluation else data if isinstance(data, dict) else {}
    rates = data.get("failure_rates") if isinstance(data, dict) else None
    try:
        row = {c: {"rate": float(rates[c]["rl"]["rate"]), "ci": [float(x) for x in rates[c]["rl"]["ci"]],
                   "n": int(rates[c]["rl"]["n"])} for c in classes}
        # the training's seed: evaluation.json's meta.seed; table.json's "seed" is the episodes' draw
        seed = int(meta["seed"] if evaluation else meta["training_seed"])
        config, sha = str(meta["config"]), str(meta["config_sha256"])
    except (KeyError, TypeError, ValueError, IndexError):
        raise UserError(f"{what} {file}: not a Table V file (failure_rates of rl for "
                        f"{', '.join(classes)}, config, config_sha256 and seed)") from None
    recorded = {k: str(meta[k]) for k in ("command", "commit") if isinstance(meta.get(k), str)}
    return {"label": f"Learned relays of {Path(config).name} (float)", "config": config, "config_sha256": sha,
            "seed": seed, "file": str(file), "failure_rates": row, **recorded}


def compare_rows(config, files: list[str], classes) -> list[dict]:
    """The results table's rows of other runs: the config's ``[report] compare`` files (relative to the
    config file that names them), then ``files`` (``--compare``, relative to the working directory)."""
    named = config.data["report"]["compare"]
    source = config.sources.get("report.compare", config.path)
    what = f"{source}: [report] compare"
    if not all(isinstance(f, str) for f in named):
        raise UserError(f"{what}: expected a list of file names (strings), got {named!r}")
    base = Path(source).parent

    def shown(f: str) -> str:   # relative to the working directory when inside it
        rel = os.path.relpath(base / f)
        return rel if not rel.startswith("..") else os.path.normpath(base / f)

    return [compare_row(shown(f), classes, what) for f in named] + [compare_row(f, classes) for f in files]


def build_setup_or_fail(config):
    from emulator.plant.types import PlantError
    from trainer.setup import build_setup

    try:
        return build_setup(config)
    except (PlantError, ValueError) as exc:   # the feeder file's, or a config section's own check
        raise UserError(f"{config.path}: {str(exc).splitlines()[0]}") from None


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
    """``{relay: (net, normalizer, metadata)}`` from ``policy_*.pt`` checkpoints (hash-checked); with
    ``plant``, each one checked to be a policy of one of its relays, of its shape, on its feeder."""
    from trainer.networks import load_checkpoint

    folder = Path(folder)
    stems = sorted(p.with_suffix("") for p in folder.glob("policy_*.pt"))
    if not stems:
        raise UserError(f"no policies (policy_<relay>.pt) in {folder}")
    out = {}
    for stem in stems:
        pt = f"{stem}.pt"
        try:
            net, norm, meta = load_checkpoint(stem)
        except (ValueError, OSError, RuntimeError) as exc:
            raise UserError(str(exc).splitlines()[0]) from None
        relay = meta.get("relay") if isinstance(meta, dict) else None
        if relay != stem.name.removeprefix("policy_"):
            raise UserError(f"{pt}: its metadata names relay {relay!r}, its file name "
                            f"{stem.name.removeprefix('policy_')!r}")
        if plant is not None:
            if relay not in plant.section.names:
                raise UserError(f"{pt}: relay {relay!r} is not a relay of the feeder's section "
                                f"({', '.join(plant.section.names)})")
            shape, want = (net.n_obs, net.n_act), (plant.agent.n_obs, plant.agent.n_actions)
            if shape != want:
                raise UserError(f"{pt}: a network of {shape[0]} observations and {shape[1]} actions, the "
                                f"plant's relays have {want[0]} and {want[1]}")
            if meta.get("feeder_sha256") != plant.feeder_hash:
                raise UserError(f"{pt} was trained on another feeder (hash mismatch)")
        out[relay] = (net, norm, meta)
    return out


def _padded(rows: list) -> np.ndarray:
    """Rows of unequal length (seeds that stopped early) as one float array, NaN past each row's end."""
    out = np.full((len(rows), max(len(r) for r in rows)), np.nan)
    for k, r in enumerate(rows):
        out[k, :len(r)] = r
    return out


def learning_curves(results: list, relays: list[str]) -> dict:
    """Mean and std over seeds of episodic reward and failure rate per relay (the paper's Fig. 3a-c).
    With early stopping the seeds train different numbers of episodes: each episode's mean and std are
    over the seeds that trained it (``seeds_training``)."""
    out = {}
    for relay in relays:
        curves = [r.curves[relay] for r in results]
        rewards = _padded([c.reward for c in curves])
        w = min(20, min(len(c.failed) for c in curves))
        kernel = np.ones(w) / w
        fail_ma = _padded([np.convolve(np.asarray(c.failed, float), kernel, mode="valid") for c in curves])
        out[relay] = {
            "episodes": rewards.shape[1],
            "seeds_training": np.isfinite(rewards).sum(0).tolist(),
            "reward_mean": np.nanmean(rewards, 0).round(3).tolist(),
            "reward_std": np.nanstd(rewards, 0).round(3).tolist(),
            "failure_rate_window": w,
            "failure_rate_mean": np.nanmean(fail_ma, 0).round(4).tolist(),
            "failure_rate_std": np.nanstd(fail_ma, 0).round(4).tolist(),
            "episodes_to_converge": [c.episodes_to_converge() for c in curves],
            "final_failure_rate": float(np.mean([np.mean(c.failed[-max(1, len(c.failed) // 10):]) for c in curves])),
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
    dqn = dqn_config(config)        # the sections' ranges before the plant is built (seconds) ...
    nested_config(config)
    plant = build_setup_or_fail(config)
    ncfg = nested_config(config, plant)   # ... then their relay names against it
    n_seeds = seeds or ncfg.seeds
    seed_list = [ncfg.seed + k for k in range(n_seeds)]
    if len(seed_list) > 1 or address is not None:
        results = train_seeds(config, seed_list, address)
    else:
        results = [train_nested(plant, dqn, ncfg, seed_list[0], progress=progress)]
    curves = learning_curves(results, plant.section.names)
    from nestrelay.report import plot_learning_curves
    from trainer.evaluate import feeder_end_relay

    end = feeder_end_relay(plant.section)   # the relay farthest downstream, and the relay above it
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
    with staged_output(out) as tmp:
        save_policies(tmp, plant, results[0], config)
        write_json(tmp / "learning_curves.json", {"seeds": seed_list, "config_sha256": config.sha256,
                                                   "freeze_trained": ncfg.freeze_trained, "relays": curves})
        plot_learning_curves(curves, tmp / "learning_curves.png", seed_list, (end, plant.section.relays[end].parent))
        write_json(tmp / "training.json", training)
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


@dataclass(frozen=True)
class BankSpec:
    """What an evaluation's banks are built from, in this process or in a Ray worker: the config, the
    float policies' folder, whether its int8 export runs too (``rl_int8``), the baselines' settings."""
    config: object
    policies_dir: str
    int8: bool
    threshold: tuple          # (pickup_a (R,), delay_steps (R,))
    inverse_time: tuple       # (pickup_a (R,), time_dial (R,))


def build_banks(spec: BankSpec, plant, loaded: dict | None = None, int8_policies: dict | None = None) -> dict:
    """``{method: bank}`` for ``spec`` on ``plant``, in the report's order (``loaded``, ``int8_policies``:
    the float and firmware policies if already loaded)."""
    from trainer import evaluate as ev

    loaded = loaded or load_policies(Path(spec.policies_dir), plant)
    banks = {"rl": ev.RLBank(plant, {r: (net, norm) for r, (net, norm, _) in loaded.items()})}
    if spec.int8:
        from nestrelay.export_stage import firmware_bank, load_firmware_policies

        int8_policies = int8_policies or load_firmware_policies(Path(spec.policies_dir) / "export")
        banks["rl_int8"] = firmware_bank(plant, int8_policies)
    banks["threshold"] = ev.ThresholdBank(plant, *spec.threshold)
    banks["inverse_time"] = ev.InverseTimeRelays(plant, *spec.inverse_time, baseline_config(spec.config))
    return banks


_WORKER_STATE: dict = {}   # per Ray worker process: the plant and banks of the last spec seen


def _worker_banks(spec: BankSpec):
    key = hashlib.sha256(pickle.dumps(spec)).hexdigest()
    if key not in _WORKER_STATE:
        import torch

        torch.set_num_threads(1)
        _WORKER_STATE.clear()
        plant = build_setup_or_fail(spec.config)
        _WORKER_STATE[key] = (plant, build_banks(spec, plant))
    return _WORKER_STATE[key]


def _ray_batch(spec: BankSpec, method: str, scen, idx, cfg, seed: int):
    from trainer import evaluate as ev

    plant, banks = _worker_banks(spec)
    return ev.run_batch(plant, banks[method], scen, idx, cfg, seed)


def _ray_security(spec: BankSpec, method: str, cfg, seed: int, hours: float) -> dict:
    from trainer import evaluate as ev

    plant, banks = _worker_banks(spec)
    return ev.security_run(plant, banks[method], cfg, seed, hours)


class RayRunner:
    """The evaluation's runs as Ray tasks (``trainer.distributed``), one per lockstep batch of
    episodes and one per method's security hours: each worker builds the plant and banks of
    ``spec`` once, and every task returns what ``trainer.evaluate.SerialRunner`` returns for it
    (episodes carry their own noise streams, so results do not depend on where a batch runs)."""

    def __init__(self, spec: BankSpec, cfg, progress: bool = True):
        self.spec, self.cfg, self.progress = spec, cfg, progress

    def episodes(self, jobs: list, desc: str) -> list:
        from trainer import evaluate as ev
        from trainer.distributed import run_tasks

        pieces = [(j, idx) for j in jobs for idx in ev.batches(len(j.scen), self.cfg)]
        parts = iter(run_tasks(_ray_batch, [(self.spec, j.method, j.scen, idx, self.cfg, j.seed)
                                            for j, idx in pieces], desc=desc if self.progress else None))
        return [ev.concat_results([next(parts) for _ in ev.batches(len(j.scen), self.cfg)]) for j in jobs]

    def security(self, methods: list[str], seed: int, hours: float, desc: str) -> dict:
        from trainer.distributed import run_tasks

        done = run_tasks(_ray_security, [(self.spec, m, self.cfg, seed, hours) for m in methods],
                         desc=desc if self.progress else None)
        return dict(zip(methods, done, strict=True))


def run_evaluation(config, policies_dir: Path, out: Path, episodes: int | None = None, progress: bool = True,
                   int8_policies: dict | None = None, security_hours: float | None = None, workers: int = 1,
                   address: str | None = None) -> dict:
    """Table V, response times, robustness and security for every method on identical episodes;
    writes the plots into ``out`` and returns the report sections. ``int8_policies``: the export's
    firmware policies (``policies_dir/export``, loaded), run too as ``rl_int8``. ``workers`` > 1 or
    an ``address``: the runs go to Ray (a local cluster of ``workers`` CPUs, or the cluster at
    ``address``), with the same results."""
    import torch

    from nestrelay import report as rp
    from trainer import evaluate as ev

    torch.set_num_threads(1)
    ecfg = eval_config(config, episodes)     # the sections' ranges before the plant is built (seconds)
    bcfg = baseline_config(config)
    plant = build_setup_or_fail(config)
    seed = int(config.data["nested"]["seed"])
    study = ev.current_study(plant, ecfg.pdf_episodes, seed + 7)
    spec = BankSpec(config, str(policies_dir), int8_policies is not None, ev.threshold_settings(plant, study, bcfg),
                    ev.inverse_time_settings(plant, bcfg))
    (th_pick, th_delay), (it_pick, it_td) = spec.threshold, spec.inverse_time
    loaded = load_policies(policies_dir, plant)
    banks = build_banks(spec, plant, loaded, int8_policies)
    with ray_session(workers, address):
        runner = (RayRunner(spec, ecfg, progress) if workers > 1 or address
                  else ev.SerialRunner(plant, banks, ecfg, progress))
        kept = {}
        failure_rates = ev.failure_rates(plant, banks, ecfg, seed + 100, progress, keep=kept, runner=runner)
        response, samples = ev.response_times(plant, kept, list(banks))
        peak_pu = plant.calibration.i_peak_pu
        floor = ev.level_floor(plant, kept, max(ecfg.robustness_pct, default=0) / 100, peak_pu)
        robustness = ev.robustness(plant, banks, ecfg, seed + 200, progress=progress, runner=runner)
        hours = ecfg.security_hours if security_hours is None else security_hours
        security = ev.security(plant, banks, ecfg, seed + 300, hours, progress, runner) if hours > 0 else {}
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
    """The int8 firmware policies of an export (``<policies>/export``) as callables, every artifact
    hash-checked, or None if there is no export folder (one without its manifest is refused)."""
    folder = Path(policies_dir) / "export"
    if not folder.is_dir():
        return None
    if not (folder / "manifest.json").is_file():
        raise UserError(f"{folder}: an export folder without manifest.json (run nestrelay export again)")
    from nestrelay.export_stage import load_firmware_policies

    return load_firmware_policies(folder)
