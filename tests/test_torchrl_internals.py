"""Fails loudly when a TorchRL release changes an internal that torchrl_tmpo relies on.

Every such use lives in ``torchrl_tmpo/collectors/torchrl_internals.py``; each test names the
attribute or function that moved, so the fix starts there.
"""

import inspect

import torch
from torchrl.collectors import Collector
from torchrl.collectors import _runner
from torchrl.envs import GymEnv

from torchrl_tmpo.collectors.torchrl_internals import (
    RUNNER_FUNCTION,
    RUNNER_QUEUE,
    frames_collected,
    runner_output_queue,
    write_batches_in_place,
)
from torchrl_tmpo.envs import WallDetourEnv

from conftest import make_chunk_policy  # noqa: E402


def test_collector_still_builds_its_rollout_buffer_from_use_buffers_and_final_rollout():
    source = inspect.getsource(Collector)
    for attribute in ("self._use_buffers", "self._final_rollout", "self._frames"):
        assert attribute in source, f"TorchRL's Collector no longer uses {attribute}: update torchrl_internals.py"
    collector = Collector(GymEnv("Pendulum-v1"), None, frames_per_batch=4, total_frames=8)
    assert sum(batch.numel() for batch in collector) == frames_collected(collector) == 8
    write_batches_in_place(collector)
    assert collector._use_buffers is True and len(collector._final_rollout.keys()) == 0
    collector.shutdown()


def test_the_worker_loop_still_receives_its_output_queue_by_this_name():
    function = getattr(_runner, RUNNER_FUNCTION, None)
    assert function is not None, f"torchrl.collectors._runner.{RUNNER_FUNCTION} is gone: update torchrl_internals.py"
    assert RUNNER_QUEUE in inspect.signature(function).parameters, (
        f"{RUNNER_FUNCTION} has no parameter {RUNNER_QUEUE!r} any more: update torchrl_internals.py"
    )


def test_runner_output_queue_finds_the_queue_of_an_enclosing_worker_loop_only():
    class Queue:
        def put(self, item):
            pass

    def _main_async_collector_impl(queue_out):  # the shape of TorchRL's worker function
        return inner()

    def inner():
        return runner_output_queue()

    queue = Queue()
    assert _main_async_collector_impl(queue) is queue
    assert runner_output_queue() is None


def test_grouped_collector_frames_count_yielded_groups():
    from torchrl_tmpo.collectors import GroupedCollector

    torch.manual_seed(0)
    collector = GroupedCollector(WallDetourEnv(4), make_chunk_policy(2, 2), num_groups=2, group_size=2,
                                 max_steps=3, total_groups=6)
    assert len(list(collector)) == 3 and collector.frames == 6
    collector.shutdown()
