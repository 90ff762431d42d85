"""TorchRL's ``RayCollector`` over ``GroupedCollector`` workers, on a local Ray instance this test starts and stops.

Ray comes with the ``dev`` extra, so this runs in ``make test``; it is bounded in time (``RAY_TEST_SECONDS``,
then the test fails instead of hanging) and checks that no Ray process outlives ``ray.shutdown()``.
"""

import functools
import signal

import psutil
import pytest
import torch
from torchrl.envs import GymEnv

from conftest import make_chunk_policy
from torchrl_tmpo.collectors.grouped_collector import GroupedCollector
from torchrl_tmpo.envs import grouped_env

ray = pytest.importorskip("ray", reason="ray comes with the dev extra: pip install -e '.[dev]'")
RAY_TEST_SECONDS = 240


def _deadline(signum, frame):
    raise TimeoutError(f"the Ray collection did not finish in {RAY_TEST_SECONDS} s")


def test_ray_collector_yields_whole_groups_from_each_worker_and_leaves_no_process():
    from torchrl.collectors.distributed import RayCollector

    before = {child.pid for child in psutil.Process().children(recursive=True)}
    # Ray's workers import what they unpickle: build the env from library objects only.
    make_env = functools.partial(grouped_env, functools.partial(GymEnv, "Pendulum-v1"), 2, 2)
    policy = make_chunk_policy(3)
    policy.generator = None
    previous = signal.signal(signal.SIGALRM, _deadline)
    signal.alarm(RAY_TEST_SECONDS)
    try:
        ray.init(num_cpus=2, include_dashboard=False, ignore_reinit_error=True, log_to_driver=False)
        collector = RayCollector(
            [make_env, make_env], policy, collector_class=GroupedCollector,
            collector_kwargs={"groups_per_batch": 2, "group_size": 2, "max_steps": 4},
            # sync=False yields one worker's batch (2 groups) at a time: 8 groups are 4 batches.
            remote_configs={"num_cpus": 1, "memory": 1024**3}, frames_per_batch=2, total_frames=8, sync=False,
        )
        try:
            batches = [batch.clone() for batch in collector]
        finally:
            collector.shutdown()
    finally:
        ray.shutdown()
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert len(batches) == 4 and all(batch.batch_size == (2,) for batch in batches)
    starts = set()
    for batch in batches:
        # (groups, members, steps, chunk, observation): every member of a group starts from the group's reset
        first = batch["transitions", "cond", "observation"].reshape(2, 2, -1, 2, 3)[:, :, 0, 0]
        assert torch.equal(first[:, 0], first[:, 1])
        starts |= {tuple(row.tolist()) for row in first[:, 0]}
    assert len(starts) == 2 * len(batches)  # every batch brings new groups: none collected twice

    # ray.shutdown() stops the raylet, the GCS and the workers: give them a moment, then none may remain.
    leftover = [child for child in psutil.Process().children(recursive=True) if child.pid not in before]
    _, alive = psutil.wait_procs(leftover, timeout=20)
    assert not alive, f"processes left after ray.shutdown(): {[(p.pid, p.name()) for p in alive]}"
