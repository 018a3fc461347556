"""BLAS threads benchmark: one DQN gradient step (``DQNAgent.train_step``, QAT on, the paper's network)
at batch 32 and 128, with numpy's OpenBLAS held to one thread (``emulator.blas``, what the trainer
does) and with it left on every core ("threaded"), each alone and in two processes side by side, as two
trainings run on this machine. The step is the compiled kernel (trainer/kernel/ndq.c), which calls no
BLAS: the two modes differ only by what else the process runs, so their ratio should be about 1.

Prints ms per step and the ratios, all measured in this one run; ``quick``: fewer steps.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time

MODES = ("pinned", "threaded")


def _step_ms(mode: str, batch: int, steps: int) -> float:
    """Mean wall ms of ``steps`` train steps of a fresh agent, all on one random minibatch."""
    import numpy as np
    import torch

    from emulator.blas import openblas
    from trainer.buffers import ReplayBatch
    from trainer.dqn import DQNAgent, DQNConfig

    torch.set_num_threads(1)
    agent = DQNAgent(DQNConfig(batch_size=batch, qat=True), seed=0)
    rng = np.random.default_rng(0)
    b = ReplayBatch(torch.from_numpy(rng.normal(size=(batch, 26)).astype(np.float32)),
                    torch.from_numpy(rng.integers(0, 11, batch)),
                    torch.from_numpy(rng.normal(size=batch).astype(np.float32)),
                    torch.from_numpy(rng.normal(size=(batch, 26)).astype(np.float32)),
                    torch.zeros(batch), torch.ones(batch), torch.full((batch,), -1))
    blas = openblas()
    before = blas[0]() if blas else 1
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode == "threaded" and blas is not None:
        blas[1](os.cpu_count() or 1)
    elif blas is not None:
        blas[1](1)

    step = agent.train_step
    try:
        for _ in range(20):
            step(b)
        t0 = time.perf_counter()
        for _ in range(steps):
            step(b)
        return 1e3 * (time.perf_counter() - t0) / steps
    finally:
        if blas is not None:
            blas[1](before)


def _worker(args, out):
    out.put(_step_ms(*args))


def _side_by_side(mode: str, batch: int, steps: int) -> float:
    """Mean of the two processes' ms per step, both running at once."""
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [ctx.Process(target=_worker, args=((mode, batch, steps), out)) for _ in range(2)]
    for p in procs:
        p.start()
    got = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(got) / len(got)


def run(quick: bool = False, config: str | None = None, seed: int | None = None) -> dict:
    from emulator.blas import openblas

    steps = 300 if quick else 2000
    result = {"cpu_count": os.cpu_count(), "openblas_controls": openblas() is not None,
              "steps": steps, "ms_per_step": {}}
    for batch in (32, 128):
        row = {}
        for mode in MODES:
            row[mode] = {"alone": round(_step_ms(mode, batch, steps), 3),
                         "side_by_side": round(_side_by_side(mode, batch, steps), 3)}
        row["threaded_over_pinned_side_by_side"] = round(
            row["threaded"]["side_by_side"] / row["pinned"]["side_by_side"], 2)
        row["threaded_over_pinned_alone"] = round(row["threaded"]["alone"] / row["pinned"]["alone"], 2)
        result["ms_per_step"][f"batch_{batch}"] = row
    return result


if __name__ == "__main__":
    import sys

    print(json.dumps({"blas": run(quick="--quick" in sys.argv)}, indent=2))
