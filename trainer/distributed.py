"""Independent runs (training seeds, evaluation batches) spread over Ray, an existing distributed
engine: one Ray task per run, scheduled by Ray on a local cluster started for the call (as many
workers as the machine has cores) or on the cluster at ``address`` (``ray start --head`` on its head
node; every node needs this package installed).

A task is a plain function of its arguments, seeded by them: it returns what the same call returns
in this process, so a sweep on Ray gives the serial sweep's results (tests/test_training.py checks it
for two training seeds). Each task runs with ``RAY_TASK_CPUS`` CPU, which is also how many threads
its products use (``trainer.nested.train_seed`` holds torch and OpenBLAS to one).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence

RAY_TASK_CPUS = 1   # CPUs Ray reserves per task (the runs are single-threaded)


def _init(address: str | None, num_cpus: int | None = None) -> None:
    import ray

    ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False,
             log_to_driver=False, logging_level="ERROR", configure_logging=False)


@contextlib.contextmanager
def ray_session(workers: int, address: str | None = None) -> Iterator[None]:
    """A Ray session for the block when ``workers`` > 1 (a local cluster of that many CPUs) or an
    ``address`` is given, shut down after it; otherwise (or with one already running) nothing."""
    import ray

    start = (workers > 1 or address is not None) and not ray.is_initialized()
    if start:
        _init(address, workers)
    try:
        yield
    finally:
        if start:
            ray.shutdown()


def run_tasks(fn: Callable, arg_sets: Sequence[tuple], address: str | None = None, desc: str | None = None) -> list:
    """``[fn(*args) for args in arg_sets]``, each call a Ray task, in the order given. ``address``:
    a running Ray cluster (``"auto"``, ``"ray://host:10001"``, ``"host:6379"``); None: a local one for
    this call, shut down after it. A Ray session already running in this process is used as it is.
    ``desc``: a progress bar of that name over the finished tasks."""
    import ray
    from tqdm.auto import tqdm

    started = not ray.is_initialized()
    if started:
        _init(address)
    try:
        task = ray.remote(num_cpus=RAY_TASK_CPUS)(fn)
        refs = [task.remote(*args) for args in arg_sets]
        with tqdm(total=len(refs), desc=desc, disable=desc is None, leave=False) as bar:
            pending = list(refs)
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                bar.update(len(done))
        return ray.get(refs)
    finally:
        if started:
            ray.shutdown()
