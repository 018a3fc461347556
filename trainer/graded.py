"""A hand-written graded counter policy in the RL relay's own observation and action space.

Not a method of the comparison: a yardstick for what the observation (docs/relay_agent.md section 3)
and the 11-action counter (section 4) allow, written as a protection engineer would grade
definite-time relays, with the counter as the timer:

* a relay arms its counter when its largest phase current rises by more than ``delta`` (pu) from one
  sample to the next (relays of height 3 and more wait for three rising samples in a row);
* the counter value grows with the relay's height in the relay tree (``counters[h]``: leaves 1, then
  5, 9, 9 by default), so a downstream relay trips first;
* an armed relay resets once its current has stopped rising for ``stop_samples`` samples (1-3): its
  downstream relay has cleared the fault, or (the weakness, section 9) the one-cycle DFT paused.

``delta`` per relay is ``delta_mult`` times the 99.9th percentile of the per-sample change of the
current magnitudes in normal operation (noise and ADC quantization). Run it through the evaluation
classes with ``python -m trainer.graded --config configs/paper.toml --episodes 300``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable

import numpy as np

from emulator.plant.scenarios import EvalClass
from trainer.plant import Plant
from trainer.sim import FeederSim


def noise_delta_pu(plant: Plant, mult: float, episodes: int = 200, seed: int = 5) -> np.ndarray:
    """(R,) ``mult`` times the 99.9th percentile of |i(n) - i(n-1)| (pu) in normal operation."""
    rng = np.random.default_rng(seed)
    sim = FeederSim(plant, 64, rng)
    sim.reset(plant.sampler.sample(rng, episodes, cls=EvalClass.NO_FAULT))
    steps = []
    for _ in range(63):
        o = sim.step().obs
        steps.append(np.abs(o[:, :, 18:21] - o[:, :, 12:15]))
    d = np.stack(steps)                                   # (T, B, R, 3)
    out = np.empty(len(plant.section.names))
    for r in range(len(out)):
        v = d[:, :, r][d[:, :, r] > 0]                    # absent phases are exactly 0
        out[r] = np.percentile(v, 99.9) if len(v) else 0.0
    return mult * out


def graded_policy(height: int, delta_pu: float, counters: tuple[int, ...], stop_samples: int) -> Callable:
    """obs (B, 26) float32 -> actions (B,) of one relay."""
    if not 1 <= stop_samples <= 3:
        raise ValueError(f"stop_samples must be 1..3 (the history has 3 steps), got {stop_samples}")
    k = counters[min(height, len(counters) - 1)]
    need = 3 if height >= 3 else 1

    def act(obs: np.ndarray) -> np.ndarray:
        i = [obs[:, 6 * j: 6 * j + 3] for j in range(4)]                    # oldest first
        d = [(i[3 - j] - i[2 - j]).max(axis=1) for j in range(3)]           # d[0]: the latest step
        rising = [x > delta_pu for x in d]
        start = np.logical_and.reduce(rising[:need])
        stopped = np.logical_and.reduce([~r for r in rising[:stop_samples]])
        idle = obs[:, 25] == 0
        a = np.zeros(len(obs), dtype=np.int64)
        a[idle & start] = k
        a[~idle & stopped] = 10
        return a

    return act


def graded_policies(plant: Plant, delta_mult: float = 5.0, counters: tuple[int, ...] = (1, 5, 9, 9),
                    stop_samples: int = 2) -> dict[str, Callable]:
    """Every relay's graded policy, for ``trainer.evaluate.CallableBank``."""
    if any(not 1 <= c <= plant.agent.counter_max for c in counters):
        raise ValueError(f"counters must be 1..{plant.agent.counter_max}, got {counters}")
    delta = noise_delta_pu(plant, delta_mult)
    return {r: graded_policy(plant.section.relays[r].height, float(delta[i]), tuple(counters), stop_samples)
            for i, r in enumerate(plant.section.names)}


def main(argv: list[str] | None = None) -> int:
    from nestrelay.config import load_config
    from nestrelay.pipeline import build_plant_or_fail
    from trainer.evaluate import CLASSES, CallableBank, EvalConfig, _batched, class_scenarios
    from trainer.failures import Failure, episode_failed

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--episodes", type=int, default=300, help="episodes per class")
    ap.add_argument("--delta-mult", type=float, default=5.0)
    ap.add_argument("--counters", default="1,5,9,9", help="counter value by tree height")
    ap.add_argument("--stop-samples", type=int, default=2)
    args = ap.parse_args(argv)
    config = load_config(args.config)
    plant = build_plant_or_fail(config)
    names = plant.section.names
    counters = tuple(int(v) for v in args.counters.split(","))
    bank = CallableBank(plant, graded_policies(plant, args.delta_mult, counters, args.stop_samples))
    out = {"config": args.config, "config_sha256": config.sha256, "episodes_per_class": args.episodes,
           "counters": counters, "stop_samples": args.stop_samples, "delta_mult": args.delta_mult, "classes": {}}
    for c, (cname, cls) in enumerate(CLASSES.items()):
        seed = 777 + c
        scen, who = class_scenarios(plant, cls, args.episodes, seed)
        res = _batched(plant, bank, scen, EvalConfig(episodes_per_class=args.episodes, batch=500), seed)
        failed = episode_failed(res.kinds)
        kinds = {}
        for q, relay in enumerate(names):
            for v in np.unique(res.kinds[:, q]):
                if v:
                    kinds[f"{relay} {Failure(v).name}"] = int((res.kinds[:, q] == v).sum())
        out["classes"][cname] = {"seed": seed, "failure_rate": round(float(failed.mean()), 4), "kinds": kinds}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
