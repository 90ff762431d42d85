"""Fails loudly when a TorchRL release changes an internal that torchrl_tmpo relies on.

Every such use lives in ``torchrl_tmpo/torchrl_internals.py`` (one test per function or
constant below); each test names the attribute or function that moved, so the fix starts there.
"""

import ast
import inspect
import pickle
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.collectors import _runner
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, GymEnv, SerialEnv
from torchrl.envs import batched_envs

import torchrl_tmpo.torchrl_internals as internals
from torchrl_tmpo.torchrl_internals import (
    PARTIAL_RESET_KEY,
    PARTIAL_STEP_KEY,
    RUNNER_FUNCTION,
    RUNNER_QUEUE,
    frames_collected,
    runner_output_queue,
    send_error_to_runner,
    wrap_step_and_reset,
    write_batches_in_place,
)
from torchrl_tmpo.envs import WallDetourEnv
from torchrl_tmpo.worker_errors import error_record

from conftest import make_chunk_policy  # noqa: E402

UPDATE = "update torchrl_tmpo/torchrl_internals.py"


def test_collector_still_builds_its_rollout_buffer_from_use_buffers_and_final_rollout():
    source = inspect.getsource(Collector)
    for attribute in ("self._use_buffers", "self._final_rollout", "self._frames"):
        assert attribute in source, f"TorchRL's Collector no longer uses {attribute}: {UPDATE}"
    collector = Collector(GymEnv("Pendulum-v1"), None, frames_per_batch=4, total_frames=8)
    assert sum(batch.numel() for batch in collector) == frames_collected(collector) == 8
    write_batches_in_place(collector)
    assert collector._use_buffers is True and len(collector._final_rollout.keys()) == 0
    collector.shutdown()


def test_the_worker_loop_still_receives_its_output_queue_by_this_name():
    function = getattr(_runner, RUNNER_FUNCTION, None)
    assert function is not None, f"torchrl.collectors._runner.{RUNNER_FUNCTION} is gone: {UPDATE}"
    assert RUNNER_QUEUE in inspect.signature(function).parameters, (
        f"{RUNNER_FUNCTION} has no parameter {RUNNER_QUEUE!r} any more: {UPDATE}"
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


def test_the_parent_reads_worker_items_by_unpickling_them_from_the_queue():
    # send_error_to_runner relies on it: the item raises while the parent unpickles it.
    source = inspect.getsource(MultiSyncCollector)
    assert "self.queue_out.get(" in source, f"MultiSyncCollector no longer reads queue_out.get(): {UPDATE}"


def test_send_error_to_runner_puts_an_item_that_raises_the_error_on_unpickling(monkeypatch):
    monkeypatch.setattr(internals, "FAILURE_GRACE_S", 0.0)

    class Queue:
        items = []

        def put(self, item, timeout=None):
            self.items.append(pickle.dumps(item))

        def close(self):
            pass

        def join_thread(self):
            pass

    def _main_async_collector_impl(queue_out):
        return send_error_to_runner(error_record(KeyError("slot 2"), "a test worker"))

    queue = Queue()
    assert _main_async_collector_impl(queue) is True
    with pytest.raises(KeyError, match="slot 2") as info:
        pickle.loads(queue.items[0])
    assert "raised in a test worker" in info.value.__notes__[-1]
    assert send_error_to_runner(error_record(KeyError("x"), "nowhere")) is False  # no worker loop


class _Counted:
    def __init__(self):
        self.calls = []

    def __call__(self, method, what):
        def wrapped(*args, **kwargs):
            self.calls.append(what)
            return method(*args, **kwargs)

        return wrapped


def test_an_envs_step_and_reset_still_go_through_its_step_and_reset_attributes():
    counted = _Counted()
    env = wrap_step_and_reset(GymEnv("Pendulum-v1"), counted)
    td = env.reset()
    env.step(td.set("action", torch.zeros(1)))
    assert counted.calls == ["reset", "step"], f"EnvBase.reset / step no longer call self._reset / _step: {UPDATE}"


def test_a_serial_env_still_steps_and_resets_its_envs_through_those_attributes():
    counters = [_Counted(), _Counted()]
    env = SerialEnv(2, [lambda i=i: wrap_step_and_reset(GymEnv("Pendulum-v1"), counters[i]) for i in range(2)])
    td = env.reset(list_of_kwargs=[{"seed": 0}, {"seed": 1}])
    env.step(td.set("action", torch.zeros(2, 1)))
    env.close()
    assert [c.calls for c in counters] == [["reset", "step"]] * 2, f"SerialEnv bypasses _reset / _step: {UPDATE}"


def test_parallel_env_workers_still_step_and_reset_their_env_through_those_methods():
    for worker in ("_run_worker_pipe_shared_mem", "_run_worker_pipe_direct"):
        source = inspect.getsource(getattr(batched_envs, worker))
        assert "env.reset(" in source and ("env.step(" in source or "env._step(" in source), (
            f"TorchRL's ParallelEnv worker {worker} no longer calls env.reset / env.step / env._step: {UPDATE}"
        )


def test_a_partial_step_mask_steps_only_its_envs():
    env = SerialEnv(2, lambda: GymEnv("Pendulum-v1"))
    td = env.reset(list_of_kwargs=[{"seed": 0}, {"seed": 1}])
    before = td["observation"].clone()
    td.set("action", torch.ones(2, 1)).set(PARTIAL_STEP_KEY, torch.tensor([True, False]))
    after = env.step(td)["next", "observation"]
    env.close()
    assert not torch.equal(after[0], before[0]), f"the {PARTIAL_STEP_KEY!r} mask no longer steps its envs: {UPDATE}"
    assert torch.equal(after[1], before[1]), f"the {PARTIAL_STEP_KEY!r} mask no longer holds the others: {UPDATE}"


class _ResetRecorder(EnvBase):
    """Batch [2]; records the entries its _reset receives."""

    def __init__(self):
        super().__init__(batch_size=[2])
        self.observation_spec = Composite(observation=Unbounded(shape=(2, 1)), shape=(2,))
        self.action_spec = Unbounded(shape=(2, 1))
        self.reward_spec = Unbounded(shape=(2, 1))
        self.received = None

    def _reset(self, tensordict=None, **kwargs):
        self.received = None if tensordict is None else tensordict.get(PARTIAL_RESET_KEY, None)
        return TensorDict({"observation": torch.zeros(2, 1), "done": torch.zeros(2, 1, dtype=torch.bool),
                           "terminated": torch.zeros(2, 1, dtype=torch.bool)}, [2])

    def _step(self, tensordict):
        raise NotImplementedError

    def _set_seed(self, seed):
        pass


def test_a_partial_reset_mask_reaches_the_envs_reset():
    env = _ResetRecorder()
    mask = torch.tensor([[True], [False]])
    env.reset(TensorDict({PARTIAL_RESET_KEY: mask}, [2]))
    assert env.received is not None and torch.equal(env.received, mask), (
        f"EnvBase.reset no longer passes the {PARTIAL_RESET_KEY!r} mask to _reset: {UPDATE}"
    )


def test_grouped_collector_frames_count_yielded_groups():
    from torchrl_tmpo.collectors import GroupedCollector

    torch.manual_seed(0)
    collector = GroupedCollector(WallDetourEnv(4), make_chunk_policy(2, 2), groups_per_batch=2, group_size=2,
                                 max_steps=3, total_groups=6)
    assert len(list(collector)) == 3 and collector.frames == 6
    collector.shutdown()


# ----------------------------------------------------------------------------- where they live


def test_no_other_module_reaches_into_torchrl_privates():
    # The private attributes above are touched in torchrl_internals.py only (the "_step" / "_reset"
    # keys are TorchRL's documented partial-step protocol, which env authors use by name).
    root = Path(internals.__file__).resolve().parent
    patterns = ("._use_buffers", "._final_rollout", "._frames", "queue_out", "._step =", "._reset =",
                "sys._getframe", RUNNER_FUNCTION)
    offenders = [f"{path.relative_to(root)}: {pattern}" for path in sorted(root.rglob("*.py"))
                 if path.name != "torchrl_internals.py" for pattern in patterns if pattern in path.read_text()]
    assert offenders == []


def test_the_internals_module_imports_only_the_worker_errors_of_this_library():
    tree = ast.parse(Path(internals.__file__).read_text())
    ours = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module
            and node.module.startswith("torchrl_tmpo")}
    assert ours == {"torchrl_tmpo.worker_errors"}  # neutral: the collectors and the envs both import it


def test_the_old_collectors_module_still_resolves_with_a_deprecation_warning():
    import torchrl_tmpo.collectors.torchrl_internals as old

    with pytest.warns(DeprecationWarning, match=r"torchrl_internals.frames_collected moved to "
                                                r"torchrl_tmpo.torchrl_internals.frames_collected"):
        assert old.frames_collected is frames_collected
