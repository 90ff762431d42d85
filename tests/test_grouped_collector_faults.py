"""GroupedCollector's edges: frame accounting, argument checks, wrapped envs, worker failures, checkpoints."""

import functools
import io
import multiprocessing
import threading

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, GymEnv, ParallelEnv, RewardScaling, SerialEnv, Transform, TransformedEnv

from torchrl_tmpo.collectors.grouped_collector import GroupedCollector
from torchrl_tmpo.tasks import WallDetourEnv
from torchrl_tmpo.envs.gymnasium_group_env import GymnasiumGroupEnv
from torchrl_tmpo.envs.shared_reset import SlotEnvFactory
from conftest import make_chunk_policy as _policy  # noqa: E402


class StepFailEnv(EnvBase):
    """Never terminates; raises on its ``fail_at``-th step since construction (None: never)."""

    def __init__(self, fail_at=None):
        super().__init__(batch_size=[])
        self.observation_spec = Composite(observation=Unbounded(shape=(2,)))
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self.fail_at, self._steps, self._seed = fail_at, 0, 0

    def _set_seed(self, seed):
        self._seed = int(seed or 0)

    def _reset(self, tensordict=None, seed=None, **kwargs):
        if seed is not None:
            self._seed = int(seed)
        return TensorDict({"observation": torch.tensor([0.0, float(self._seed)]),
                           "done": torch.tensor([False]), "terminated": torch.tensor([False])}, [])

    def _step(self, tensordict):
        self._steps += 1
        if self._steps == self.fail_at:
            raise ValueError(f"simulator exploded at step {self._steps}")
        return TensorDict({"observation": torch.tensor([float(self._steps), float(self._seed)]),
                           "reward": -tensordict["action"].abs(), "done": torch.tensor([False]),
                           "terminated": torch.tensor([False])}, [])


def _slot_factories(failing_slot=None, fail_at=None, slots=4):
    return [SlotEnvFactory(functools.partial(StepFailEnv, fail_at if slot == failing_slot else None), slot)
            for slot in range(slots)]


def _healthy_worker_env():
    return SerialEnv(4, _slot_factories())


def _failing_worker_env():
    # max_steps=2 below: the first batch takes steps 1-2, the second one fails at step 3.
    return SerialEnv(4, _slot_factories(failing_slot=2, fail_at=3))


def _pendulum_groups():
    return SerialEnv(4, lambda: GymEnv("Pendulum-v1"))



def _alive_children():
    return [process for process in multiprocessing.active_children() if process.is_alive()]


# ----------------------------------------------------------------------------- frames and arguments


def test_total_groups_bounds_the_run_and_frames_count_groups():
    collector = GroupedCollector(WallDetourEnv(4), _policy(2, 2), groups_per_batch=2, group_size=2, max_steps=3,
                                 total_groups=6)
    assert len(collector) == 3
    batches = list(collector)
    assert len(batches) == 3 and collector.frames == 6
    assert [batch["collector", "traj_ids"].tolist() for batch in batches] == [[0, 1], [2, 3], [4, 5]]
    collector.shutdown()


def test_single_query_batches_are_written_in_place():
    # max_steps <= H': T = 1 query. Multi-process runners (return_same_td) write every batch in
    # place into the first one, which must own its memory (path_weight was an expanded view).
    collector = GroupedCollector(WallDetourEnv(4), _policy(2, 2), groups_per_batch=2, group_size=2, max_steps=2,
                                 total_groups=4, return_same_td=True)
    first = next(iterator := iter(collector)).clone()
    second = next(iterator)
    collector.shutdown()
    assert torch.equal(second["trajectories", "path_weight"], torch.ones(2, 2, 2))  # one query of n=2 steps
    assert not torch.equal(first["transitions", "cond", "observation"], second["transitions", "cond", "observation"])


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"total_frames": 24}, ValueError, r"pass total_groups .* instead of total_frames=24"),
        ({"frames_per_batch": 8}, ValueError, r"frames_per_batch must be 2 for each collector, got 8"),
        ({"total_groups": 3}, ValueError,
         r"total_groups must be -1 \(endless\) or a positive multiple of groups_per_batch=2.*got 3"),
        ({"total_groups": 4.0}, TypeError, r"total_groups must be an integer, got 4.0 \(float\)"),
        ({"max_steps": 0}, ValueError, r"max_steps must be an integer >= 1, got 0\."),
        ({"max_steps": -3}, ValueError, r"max_steps must be an integer >= 1, got -3\."),
        ({"max_steps": 2.5}, TypeError, r"max_steps must be an integer, got 2.5 \(float\)"),
        ({"max_steps": True}, TypeError, r"max_steps must be an integer, got True \(bool\)"),
        ({"groups_per_batch": 0}, ValueError, r"groups_per_batch must be an integer >= 1, got 0\."),
        ({"groups_per_batch": None}, TypeError, r"GroupedCollector needs groups_per_batch"),
        ({"group_size": 1}, ValueError, r"group_size must be an integer >= 2, got 1\."),
        ({"group_size": 2.0}, TypeError, r"group_size must be an integer, got 2.0 \(float\)"),
        ({"seed": 1.5}, TypeError, r"seed must be an integer, got 1.5 \(float\)"),
        ({"trajectory_score": "sum"}, ValueError, r"trajectory_score must be one of \('length_normalized', 'exact'\)"),
        ({"num_groups": 2}, TypeError, r"got both groups_per_batch= and num_groups=, its deprecated name"),
    ],
    ids=["total_frames", "frames_per_batch", "total_groups", "total_groups_float", "max_steps_0",
         "max_steps_negative", "max_steps_float", "max_steps_bool", "groups_per_batch", "groups_per_batch_missing",
         "group_size", "group_size_float", "seed_float", "trajectory_score", "both_names"],
)
def test_bad_arguments_are_named(kwargs, error, message):
    # torchrl_tmpo.checks' wording: TypeError for a wrong type, ValueError for a value out of range.
    arguments = {"groups_per_batch": 2, "group_size": 2, "max_steps": 4, **kwargs}
    with pytest.raises(error, match=message):
        GroupedCollector(WallDetourEnv(4), _policy(2, 2), **arguments)


def test_the_frames_torchrl_runners_pass_are_accepted():
    # What MultiSyncCollector hands a worker: its share of frames_per_batch and total_frames=-1.
    collector = GroupedCollector(WallDetourEnv(4), _policy(2, 2), groups_per_batch=2, group_size=2, max_steps=3,
                                 frames_per_batch=2, total_frames=-1)
    assert collector.total_frames == float("inf") and collector.requested_frames_per_batch == 2
    collector.shutdown()


def test_multi_sync_collector_with_a_wrong_frames_per_batch_names_it():
    from torchrl.collectors import MultiSyncCollector

    policy = _policy(3, generator=False)
    with pytest.raises(ValueError, match=r"frames_per_batch must be 2 for each collector, got 4"):
        # 8 frames over 2 workers: 4 per worker, but a worker's batch holds groups_per_batch=2 groups.
        MultiSyncCollector([_pendulum_groups, _pendulum_groups], policy,
                           collector_class=functools.partial(GroupedCollector, groups_per_batch=2, group_size=2,
                                                             max_steps=2),
                           frames_per_batch=8, total_frames=16, cat_results=0, use_buffers=True)
    for process in _alive_children():  # a failed construction leaves its workers to the garbage collector
        process.join(timeout=15)
    assert not _alive_children()


# ----------------------------------------------------------------------------- wrapped batched envs


def test_a_transformed_serial_env_collects():
    env = TransformedEnv(SerialEnv(4, lambda: GymEnv("Pendulum-v1")), RewardScaling(loc=0.0, scale=2.0))
    collector = GroupedCollector(env, _policy(3), groups_per_batch=2, group_size=2, max_steps=3, total_groups=2)
    (td,) = list(collector)
    buffer = io.BytesIO()
    torch.save(collector.state_dict(), buffer)  # TorchRL saves the transform's state
    collector.shutdown()
    buffer.seek(0)
    assert torch.load(buffer, weights_only=True)["env_state_dict"]["scale"] == 2.0
    assert td.batch_size == (2,)
    assert torch.equal(td["trajectories", "env_steps"], torch.full((2, 2), 3))
    first = td["transitions", "cond", "observation"].reshape(2, 2, -1, 2, 3)[:, :, 0, 0]  # query 0, step 0
    assert torch.equal(first[:, 0], first[:, 1]) and not torch.equal(first[0, 0], first[1, 0])
    # The transform's reward reaches the episode reward: Pendulum's rewards are <= 0, scaled by 2.
    plain = GroupedCollector(SerialEnv(4, lambda: GymEnv("Pendulum-v1")), _policy(3), groups_per_batch=2, group_size=2,
                             max_steps=3, total_groups=2)
    (unscaled,) = list(plain)
    plain.shutdown()
    torch.testing.assert_close(td["trajectories", "episode_reward"], 2 * unscaled["trajectories", "episode_reward"])


class LockingTransform(Transform):
    """A transform whose state holds an object that weights_only loading refuses (a lock)."""

    def get_extra_state(self):
        return {"lock": threading.Lock(), "calls": 3}

    def set_extra_state(self, state):
        self.loaded_extra_state = state


def test_non_plain_env_state_is_left_out_with_a_warning():
    env = TransformedEnv(WallDetourEnv(4), LockingTransform())
    collector = GroupedCollector(env, _policy(2, 2), groups_per_batch=2, group_size=2, max_steps=2, total_groups=4)
    next(iter(collector))
    with pytest.warns(UserWarning, match=r"leaves out state_dict\(\)\['env_state_dict'\]\['_extra_state'\]\['lock'\] \(lock\)"):
        state = collector.state_dict()
    collector.shutdown()
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    assert torch.load(buffer, weights_only=True)["env_state_dict"]["_extra_state"] == {"calls": 3}


# ----------------------------------------------------------------------------- worker failures
# One channel (torchrl_tmpo.worker_errors): wherever the slot's env raised, the main process raises
# the same error, the slot's own type, message and cause, as the in-process SerialEnv does.

SLOT_ERROR = "the env of slot 2 raised during a step: ValueError('simulator exploded at step 3')"


def _assert_the_slots_own_error(error, *notes):
    assert type(error) is RuntimeError and str(error) == SLOT_ERROR
    assert type(error.__cause__) is ValueError and str(error.__cause__) == "simulator exploded at step 3"
    text = "\n".join(getattr(error, "__notes__", ()))
    assert all(note in text for note in notes), text


def test_an_in_process_env_error_reaches_the_caller_as_the_slots_own_error():
    collector = GroupedCollector(SerialEnv(4, _slot_factories(failing_slot=2, fail_at=3)), _policy(2),
                                 groups_per_batch=2, group_size=2, max_steps=4, total_groups=2)
    with pytest.raises(RuntimeError) as info:
        next(iter(collector))
    _assert_the_slots_own_error(info.value)
    assert not getattr(info.value, "__notes__", None)  # raised here: nothing added


def test_a_parallel_env_worker_error_reaches_the_main_process():
    env = ParallelEnv(4, _slot_factories(failing_slot=2, fail_at=3))
    collector = GroupedCollector(env, _policy(2), groups_per_batch=2, group_size=2, max_steps=4, total_groups=2)
    with pytest.raises(RuntimeError) as info:
        next(iter(collector))
    _assert_the_slots_own_error(info.value, "raised in the ParallelEnv worker of slot 2 (pid",
                                "its traceback there:", "simulator exploded at step 3", "worker 2 dead")
    assert not _alive_children()
    assert all(factory.pop_error_record() is None for factory in env.create_env_fn)  # read once, then deleted


def test_a_multi_sync_worker_error_reaches_the_main_process():
    from torchrl.collectors import MultiSyncCollector

    policy = _policy(2, generator=False)  # torch.Generator does not pickle to the worker processes
    collector = MultiSyncCollector(
        [_healthy_worker_env, _failing_worker_env], policy,
        collector_class=functools.partial(GroupedCollector, groups_per_batch=2, group_size=2, max_steps=2),
        frames_per_batch=4, total_frames=12, cat_results=0, use_buffers=True,
    )
    batches = []
    try:
        with pytest.raises(RuntimeError) as info:
            for batch in collector:
                batches.append(batch.clone())
    finally:
        collector.shutdown()
    assert len(batches) == 1  # the second batch fails
    _assert_the_slots_own_error(info.value, "raised in GroupedCollector worker 1 of a TorchRL multi-process collector",
                                "its traceback there:", "simulator exploded at step 3")
    assert not _alive_children()


class _NeedsKeyword(Exception):
    def __init__(self, *, code):
        super().__init__(f"failed with code {code}")


@pytest.mark.parametrize("error, rebuilt_type, message", [
    (KeyError("slot 3"), KeyError, "'slot 3'"),
    (ValueError("bad", 2), ValueError, "('bad', 2)"),
    (_NeedsKeyword(code=4), None, "test_grouped_collector_faults._NeedsKeyword: failed with code 4"),
    (RuntimeError(torch.ones(1)), None, "builtins.RuntimeError: tensor([1.])"),
])
def test_an_error_record_travels_as_json_and_rebuilds_the_workers_error(error, rebuilt_type, message):
    import json

    from torchrl_tmpo.worker_errors import WorkerError, add_note, error_record, rebuild_error

    try:
        raise error
    except Exception as raised:
        add_note(raised, "a note of the worker")
        record = json.loads(json.dumps(error_record(raised, "a test worker")))  # the report file's transport
    rebuilt = rebuild_error(record)
    # A type that does not rebuild from its arguments (or whose module is not loaded) is named.
    assert type(rebuilt) is (rebuilt_type or WorkerError) and str(rebuilt) == message
    assert rebuilt.__notes__[0] == "a note of the worker" and rebuilt.__notes__[1].startswith("raised in a test worker")
    assert "raise error" in rebuilt.__notes__[1]  # the worker's traceback


def test_an_error_of_a_module_the_main_process_never_imported_is_not_imported():
    import sys

    from torchrl_tmpo.worker_errors import WorkerError, rebuild_error

    record = {"module": "json.tool", "qualname": "Thing", "type": "json.tool.Thing", "args": ["x"], "message": "x"}
    assert "json.tool" not in sys.modules
    rebuilt = rebuild_error(record)
    assert type(rebuilt) is WorkerError and rebuilt.type_name == "json.tool.Thing" and "json.tool" not in sys.modules


def test_the_old_worker_error_name_is_deprecated():
    import torchrl_tmpo.collectors.grouped_collector as module

    with pytest.warns(DeprecationWarning, match="GroupedCollectorWorkerError is deprecated and no longer raised"):
        assert issubclass(module.GroupedCollectorWorkerError, RuntimeError)


def test_a_closed_gymnasium_group_env_says_it_is_closed():
    import gymnasium

    env = GymnasiumGroupEnv(functools.partial(gymnasium.make, "Pendulum-v1"), 4)
    collector = GroupedCollector(env, _policy(3), groups_per_batch=2, group_size=2, max_steps=2, total_groups=2)
    assert len(list(collector)) == 1  # reaching total_groups, TorchRL closes the env
    seeds = TensorDict({"group_seed": torch.tensor([0, 0, 1, 1])}, [4])
    with pytest.raises(RuntimeError, match=r"cannot reset GymnasiumGroupEnv\(num_envs=4\): it is closed"):
        env.reset(seeds)
    with pytest.raises(RuntimeError, match=r"cannot step GymnasiumGroupEnv\(num_envs=4\): it is closed"):
        env._step(TensorDict({"action": torch.zeros(4, 1)}, [4]))
    collector.shutdown()


# ----------------------------------------------------------------------------- checkpoints


def _wall_collector(generator=True):
    return GroupedCollector(WallDetourEnv(4, max_steps=6), _policy(2, 2, generator=generator), groups_per_batch=2,
                            group_size=2, max_steps=6, total_groups=6, seed=11)


def _assert_bitwise_equal(got, expected):
    assert set(got.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        assert torch.equal(got[key], expected[key]), key


def test_a_resumed_collector_continues_bitwise():
    uninterrupted = _wall_collector()
    expected = list(uninterrupted)
    uninterrupted.shutdown()
    assert len(expected) == 3 and not torch.equal(expected[0]["transitions", "cond", "observation"],
                                                  expected[1]["transitions", "cond", "observation"])

    interrupted = _wall_collector()
    next(iter(interrupted))
    buffer = io.BytesIO()
    torch.save(interrupted.state_dict(), buffer)
    interrupted.shutdown()
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    assert state["iteration"] == 1 and state["base_seed"] == 11
    assert state["frames"] == 2 and state["generator"].dtype == torch.uint8

    torch.manual_seed(1234)  # the policy's own generator, not the global RNG, drives the noise
    resumed = _wall_collector()  # fresh env, fresh policy (same weights, generator at its seed)
    resumed.load_state_dict(state)
    rest = list(resumed)
    resumed.shutdown()
    assert len(rest) == 2  # total_groups=6: 2 groups done, 2 batches left
    _assert_bitwise_equal(rest[0], expected[1])
    _assert_bitwise_equal(rest[1], expected[2])


def test_a_state_in_the_old_nested_layout_still_resumes_bitwise():
    uninterrupted = _wall_collector()
    expected = list(uninterrupted)
    uninterrupted.shutdown()
    interrupted = _wall_collector()
    next(iter(interrupted))
    state = interrupted.state_dict()
    interrupted.shutdown()
    # torchrl_tmpo 0.7's layout: the collector's entries nested under "grouped_collector".
    old = {key: value for key, value in state.items() if key not in ("iteration", "base_seed", "generator")}
    old["grouped_collector"] = {"iteration": 1, "base_seed": 11, "policy_generator_state": state["generator"]}
    resumed = _wall_collector()
    with pytest.warns(DeprecationWarning, match=r"0.7 layout \(its entries under 'grouped_collector'\)"):
        resumed.load_state_dict(old)
    rest = list(resumed)
    resumed.shutdown()
    assert len(rest) == 2 and resumed.iteration == 3
    _assert_bitwise_equal(rest[0], expected[1])
    _assert_bitwise_equal(rest[1], expected[2])


def test_the_noise_source_of_state_and_policy_must_match():
    collector = _wall_collector(generator=False)
    next(iter(collector))
    state = collector.state_dict()
    collector.shutdown()
    assert "generator" not in state
    with pytest.raises(ValueError, match=r"no 'generator_state' .*global RNG.*torch.set_rng_state"):
        _wall_collector(generator=True).load_state_dict(state)
    seeded = _wall_collector(generator=True)
    next(iter(seeded))
    seeded_state = seeded.state_dict()
    seeded.shutdown()
    with pytest.raises(ValueError, match=r"holds 'generator_state' .*this policy has generator=None"):
        _wall_collector(generator=False).load_state_dict(seeded_state)
    with pytest.raises(KeyError, match=r"the state has no \['iteration'\] entry"):
        _wall_collector().load_state_dict({key: value for key, value in state.items() if key != "iteration"})
