"""Training benchmark: the simulator's environment steps per second, the trainer's gradient steps per
second against a plain torch DQN update loop timed in the same run, and the wall time of the full
nested training of the product preset (configs/product.toml) and of the quick preset.

- ``env_steps_per_s``: the batched simulator on the training mix with null actions at the trainer's
  batch of episodes (candidates x parallel_envs);
- ``grad_steps_per_s``: ``DQNAgent.update`` of the product preset's [dqn] with its candidates stacked,
  per candidate (one candidate's gradient step is one step), on replay buffers of the plant's own
  transitions (null-action episodes of the training mix, the first stage's relay, labelled by its
  teacher);
- ``reference_grad_steps_per_s``: the update loop of CleanRL's dqn.py (sample a minibatch, the target
  network's max on s', MSE, ``zero_grad`` / ``backward`` / ``Adam.step``, soft target update) in plain
  torch on the same network (float, the product's hidden widths) and batch size, from the same
  transitions, alternated with the trainer's in ``UPDATE_REPS`` rounds (medians);
  ``update_time_ratio`` is the trainer's time per step over the reference's (the trainer's step also
  does double DQN, advantage learning, the large-margin loss and, with QAT, the fake quantization);
- ``product`` / ``quick``: ``trainer.nested.train_nested`` of each preset, its wall time, config hash
  and per relay the episodes trained (early stopping) and the kept network's validation failure rate.

The machine's 1-minute load average before and after is reported with them (a shared machine's
numbers mean little without it). ``quick``: the quick preset's nested run only, fewer update rounds.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

UPDATE_REPS = 5            # alternated rounds of trainer and reference updates
UPDATE_CALLS = 100         # update() calls per round (each gradient_steps steps per candidate)
SIM_BATCHES = 4            # simulator batches timed for env_steps_per_s


def _transitions(plant, ncfg, rng, relay: str, n_batches: int):
    """(obs, next_obs, rewards, dones) of ``relay`` from null-action episodes of the training mix,
    and the simulator's environment steps per second while collecting them."""
    from trainer.nested import training_scenarios
    from trainer.sim import FeederSim

    r = plant.section.names.index(relay)
    E = ncfg.candidates * ncfg.parallel_envs
    sim = FeederSim(plant, plant.episode_steps, rng)
    obs, nxt, rew, done = [], [], [], []
    steps, t_s = 0, 0.0
    for _ in range(n_batches):
        o = sim.reset(training_scenarios(plant, rng, E, [relay], ncfg))
        for _ in range(plant.episode_steps):
            t0 = time.perf_counter()
            res = sim.step()
            t_s += time.perf_counter() - t0
            steps += E
            live = res.live[:, r]
            obs.append(o[live, r])
            nxt.append(res.obs[live, r])
            rew.append(res.reward[live, r])
            done.append(res.done[live, r])
            o = res.obs
    cat = [np.concatenate(x) for x in (obs, nxt, rew, done)]
    return cat, steps / t_s


def update_rates(plant, dqn, ncfg, rng, reps: int = UPDATE_REPS, calls: int = UPDATE_CALLS) -> dict:
    """The trainer's and the plain torch loop's gradient steps per second (see the module docstring)."""
    import torch
    import torch.nn.functional as F

    from emulator.blas import one_blas_thread
    from trainer.dqn import DQNAgent
    from trainer.nested import fit_normalizer, stages_for
    from trainer.networks import QNetwork
    from trainer.observation import phase_rotations
    from trainer.teacher import teacher_policies

    relay = stages_for(plant, ncfg.train_equal_height_together)[0][0]
    (obs, nxt, rew, done), env_rate = _transitions(plant, ncfg, rng, relay, SIM_BATCHES)
    teacher = teacher_policies(plant, **plant.teacher.settings())[relay]
    act = rng.integers(0, plant.agent.n_actions, len(obs))
    C = ncfg.candidates
    agent = DQNAgent(dqn, plant.agent.n_obs, plant.agent.n_actions, seed=list(range(C)),
                     normalizer=fit_normalizer(plant, rng, ncfg.normalizer_episodes, plant.section.names.index(relay)),
                     symmetries=phase_rotations(plant.agent.history) if relay in ncfg.phase_rotation else ())
    for c in range(C):
        agent.observe(obs, act, rew, nxt, done, teacher_action=teacher(obs), candidate=c)
    # the reference: CleanRL dqn.py's update, plain torch, the same network and batch
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        q, q_target = QNetwork(plant.agent.n_obs, plant.agent.n_actions, dqn.hidden), \
            QNetwork(plant.agent.n_obs, plant.agent.n_actions, dqn.hidden)
    q_target.load_state_dict(q.state_dict())
    optimizer = torch.optim.Adam(q.parameters(), lr=dqn.learning_rate)
    norm = agent.normalizer
    t_obs, t_next = torch.from_numpy(norm.apply(obs)), torch.from_numpy(norm.apply(nxt))
    t_act, t_rew, t_done = (torch.from_numpy(np.asarray(a)) for a in (act, rew.astype(np.float32),
                                                                       done.astype(np.float32)))
    ref_rng = np.random.default_rng(1)

    def reference_step() -> None:
        idx = torch.from_numpy(ref_rng.integers(0, len(obs), dqn.batch_size))
        with torch.no_grad():
            target_max, _ = q_target(t_next[idx]).max(dim=1)
            td_target = t_rew[idx] + dqn.gamma * target_max * (1 - t_done[idx])
        old_val = q(t_obs[idx]).gather(1, t_act[idx].unsqueeze(1)).squeeze()
        loss = F.mse_loss(td_target, old_val)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        for tp, p in zip(q_target.parameters(), q.parameters(), strict=True):
            tp.data.copy_(dqn.tau * p.data + (1.0 - dqn.tau) * tp.data)

    n_ref = calls * dqn.gradient_steps // dqn.train_every
    mine, ref = [], []
    with one_blas_thread():
        agent.update(10)
        for _ in range(10):
            reference_step()
        for _ in range(reps):
            before = agent.updates.sum()
            t0 = time.perf_counter()
            agent.update(calls)
            mine.append((agent.updates.sum() - before) / (time.perf_counter() - t0))
            t0 = time.perf_counter()
            for _ in range(n_ref):
                reference_step()
            ref.append(n_ref / (time.perf_counter() - t0))
    g, r = float(np.median(mine)), float(np.median(ref))
    return {"env_steps_per_s": round(env_rate, 1), "grad_steps_per_s": round(g, 1),
            "reference_grad_steps_per_s": round(r, 1), "update_time_ratio": round(r / g, 3),
            "update_candidates": C, "update_relay": relay, "batch_size": dqn.batch_size, "qat": dqn.qat}


def nested_run(cfg) -> dict:
    """The full nested training of ``cfg`` (its seed): wall time, config hash, per relay the episodes
    trained and the kept network's validation failure rate."""
    from nestrelay.pipeline import dqn_config, nested_config
    from trainer.nested import train_nested
    from trainer.setup import build_setup

    plant = build_setup(cfg)
    ncfg = nested_config(cfg, plant)
    result = train_nested(plant, dqn_config(cfg), ncfg, ncfg.seed, progress=False)
    return {"nested_wall_s": round(result.wall_s, 2), "config": cfg.path, "config_sha256": cfg.sha256,
            "seed": ncfg.seed, "episodes_per_relay": ncfg.episodes_per_relay, "candidates": ncfg.candidates,
            "select_patience": ncfg.select_patience, "stages": result.stages,
            "relays": {r: {"episodes": len(c.reward), "episodes_to_converge": c.episodes_to_converge(),
                           "validation_failure_rate": None if np.isnan(result.validation[r])
                           else round(result.validation[r], 4)} for r, c in result.curves.items()}}


def run(quick: bool = False, config: str | None = None, seed: int | None = None) -> dict:
    import torch

    from nestrelay.config import CONFIG_DIR, load_config
    from nestrelay.pipeline import dqn_config, nested_config
    from trainer.setup import build_setup

    torch.set_num_threads(1)
    load = [round(os.getloadavg()[0], 2)]
    product = load_config(config or CONFIG_DIR / "product.toml", seed)
    plant = build_setup(product)
    ncfg = nested_config(product, plant)
    out = update_rates(plant, dqn_config(product), ncfg, np.random.default_rng(ncfg.seed),
                       reps=2 if quick else UPDATE_REPS)
    if not quick:
        out["product"] = nested_run(product)
    out["quick"] = nested_run(load_config(CONFIG_DIR / "quick.toml", seed))
    load.append(round(os.getloadavg()[0], 2))
    out["load_avg_1min"] = load
    out["cpu_count"] = os.cpu_count()
    return out


if __name__ == "__main__":
    import sys

    print(json.dumps({"training": run(quick="--quick" in sys.argv)}, indent=2))
