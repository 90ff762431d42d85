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

from torchrl_tmpo.collectors.grouped_collector import GROUPED_STATE_KEY, GroupedCollector, GroupedCollectorWorkerError
from torchrl_tmpo.envs import WallDetourEnv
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
    collector = GroupedCollector(WallDetourEnv(4), _policy(2, 2), num_groups=2, group_size=2, max_steps=3,
                                 total_groups=6)
    assert len(collector) == 3
    batches = list(collector)
    assert len(batches) == 3 and collector.frames == 6
    assert [batch["collector", "traj_ids"].tolist() for batch in batches] == [[0, 1], [2, 3], [4, 5]]
    collector.shutdown()


def test_single_query_batches_are_written_in_place():
    # max_steps <= H': T = 1 query. Multi-process runners (return_same_td) write every batch in
    # place into the first one, which must own its memory (path_weight was an expanded view).
    collector = GroupedCollector(WallDetourEnv(4), _policy(2, 2), num_groups=2, group_size=2, max_steps=2,
                                 total_groups=4, return_same_td=True)
    first = next(iterator := iter(collector)).clone()
    second = next(iterator)
    collector.shutdown()
    assert torch.equal(second["trajectories", "path_weight"], torch.ones(2, 2, 2))  # one query of n=2 steps
    assert not torch.equal(first["transitions", "cond", "observation"], second["transitions", "cond", "observation"])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"total_frames": 24}, r"pass total_groups .* instead of total_frames=24"),
        ({"frames_per_batch": 8}, r"frames_per_batch must be 2 for each collector, got 8"),
        ({"total_groups": 3}, r"total_groups must be -1 \(endless\) or a positive multiple of num_groups=2.*got 3"),
        ({"max_steps": 0}, r"max_steps must be an integer >= 1, got 0"),
        ({"max_steps": -3}, r"max_steps must be an integer >= 1, got -3"),
        ({"max_steps": 2.5}, r"max_steps must be an integer >= 1, got 2.5"),
        ({"max_steps": True}, r"max_steps must be an integer >= 1, got True"),
        ({"num_groups": 0}, r"num_groups must be an integer >= 1, got 0"),
        ({"group_size": 2.0}, r"group_size must be an integer >= 2 .*got 2.0"),
    ],
    ids=["total_frames", "frames_per_batch", "total_groups", "max_steps_0", "max_steps_negative",
         "max_steps_float", "max_steps_bool", "num_groups", "group_size_float"],
)
def test_bad_arguments_are_named(kwargs, message):
    arguments = {"num_groups": 2, "group_size": 2, "max_steps": 4, **kwargs}
    with pytest.raises(ValueError, match=message):
        GroupedCollector(WallDetourEnv(4), _policy(2, 2), **arguments)


def test_the_frames_torchrl_runners_pass_are_accepted():
    # What MultiSyncCollector hands a worker: its share of frames_per_batch and total_frames=-1.
    collector = GroupedCollector(WallDetourEnv(4), _policy(2, 2), num_groups=2, group_size=2, max_steps=3,
                                 frames_per_batch=2, total_frames=-1)
    assert collector.total_frames == float("inf") and collector.requested_frames_per_batch == 2
    collector.shutdown()


def test_multi_sync_collector_with_a_wrong_frames_per_batch_names_it():
    from torchrl.collectors import MultiSyncCollector

    policy = _policy(3, generator=False)
    with pytest.raises(ValueError, match=r"frames_per_batch must be 2 for each collector, got 4"):
        # 8 frames over 2 workers: 4 per worker, but a worker's batch holds num_groups=2 groups.
        MultiSyncCollector([_pendulum_groups, _pendulum_groups], policy,
                           collector_class=functools.partial(GroupedCollector, num_groups=2, group_size=2, max_steps=2),
                           frames_per_batch=8, total_frames=16, cat_results=0, use_buffers=True)
    for process in _alive_children():  # a failed construction leaves its workers to the garbage collector
        process.join(timeout=15)
    assert not _alive_children()


# ----------------------------------------------------------------------------- wrapped batched envs


def test_a_transformed_serial_env_collects():
    env = TransformedEnv(SerialEnv(4, lambda: GymEnv("Pendulum-v1")), RewardScaling(loc=0.0, scale=2.0))
    collector = GroupedCollector(env, _policy(3), num_groups=2, group_size=2, max_steps=3, total_groups=2)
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
    plain = GroupedCollector(SerialEnv(4, lambda: GymEnv("Pendulum-v1")), _policy(3), num_groups=2, group_size=2,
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
    collector = GroupedCollector(env, _policy(2, 2), num_groups=2, group_size=2, max_steps=2, total_groups=4)
    next(iter(collector))
    with pytest.warns(UserWarning, match=r"leaves out state_dict\(\)\['env_state_dict'\]\['_extra_state'\]\['lock'\] \(lock\)"):
        state = collector.state_dict()
    collector.shutdown()
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    assert torch.load(buffer, weights_only=True)["env_state_dict"]["_extra_state"] == {"calls": 3}


# ----------------------------------------------------------------------------- worker failures


def test_a_parallel_env_worker_error_reaches_the_main_process():
    env = ParallelEnv(4, _slot_factories(failing_slot=2, fail_at=3))
    collector = GroupedCollector(env, _policy(2), num_groups=2, group_size=2, max_steps=4, total_groups=2)
    with pytest.raises(RuntimeError) as info:
        next(iter(collector))
    message = str(info.value)
    assert "the env of slot 2 raised during a step: ValueError('simulator exploded at step 3')" in message
    assert "Traceback in the env's worker process" in message and "worker 2 dead" in message
    assert not _alive_children()
    assert all(factory.pop_error_report() is None for factory in env.create_env_fn)  # read once, then deleted


def test_a_multi_sync_worker_error_reaches_the_main_process():
    from torchrl.collectors import MultiSyncCollector

    policy = _policy(2, generator=False)  # torch.Generator does not pickle to the worker processes
    collector = MultiSyncCollector(
        [_healthy_worker_env, _failing_worker_env], policy,
        collector_class=functools.partial(GroupedCollector, num_groups=2, group_size=2, max_steps=2),
        frames_per_batch=4, total_frames=12, cat_results=0, use_buffers=True,
    )
    batches = []
    try:
        with pytest.raises(GroupedCollectorWorkerError) as info:
            for batch in collector:
                batches.append(batch.clone())
    finally:
        collector.shutdown()
    assert len(batches) == 1  # the second batch fails
    message = str(info.value)
    assert message.startswith("GroupedCollector worker 1 failed during a rollout: RuntimeError: the env of slot 2 "
                              "raised during a step: ValueError('simulator exploded at step 3')")
    assert "Traceback in the worker process" in message
    assert not _alive_children()


def test_a_closed_gymnasium_group_env_says_it_is_closed():
    import gymnasium

    env = GymnasiumGroupEnv(functools.partial(gymnasium.make, "Pendulum-v1"), 4)
    collector = GroupedCollector(env, _policy(3), num_groups=2, group_size=2, max_steps=2, total_groups=2)
    assert len(list(collector)) == 1  # reaching total_groups, TorchRL closes the env
    seeds = TensorDict({"group_seed": torch.tensor([0, 0, 1, 1])}, [4])
    with pytest.raises(RuntimeError, match=r"cannot reset GymnasiumGroupEnv\(num_envs=4\): it is closed"):
        env.reset(seeds)
    with pytest.raises(RuntimeError, match=r"cannot step GymnasiumGroupEnv\(num_envs=4\): it is closed"):
        env._step(TensorDict({"action": torch.zeros(4, 1)}, [4]))
    collector.shutdown()


# ----------------------------------------------------------------------------- checkpoints


def _wall_collector(generator=True):
    return GroupedCollector(WallDetourEnv(4, max_steps=6), _policy(2, 2, generator=generator), num_groups=2,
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
    assert state[GROUPED_STATE_KEY]["iteration"] == 1 and state[GROUPED_STATE_KEY]["base_seed"] == 11
    assert state["frames"] == 2 and state[GROUPED_STATE_KEY]["policy_generator_state"].dtype == torch.uint8

    torch.manual_seed(1234)  # the policy's own generator, not the global RNG, drives the noise
    resumed = _wall_collector()  # fresh env, fresh policy (same weights, generator at its seed)
    resumed.load_state_dict(state)
    rest = list(resumed)
    resumed.shutdown()
    assert len(rest) == 2  # total_groups=6: 2 groups done, 2 batches left
    _assert_bitwise_equal(rest[0], expected[1])
    _assert_bitwise_equal(rest[1], expected[2])


def test_the_noise_source_of_state_and_policy_must_match():
    collector = _wall_collector(generator=False)
    next(iter(collector))
    state = collector.state_dict()
    collector.shutdown()
    assert "policy_generator_state" not in state[GROUPED_STATE_KEY]
    with pytest.raises(ValueError, match=r"no 'generator_state' .*global RNG.*torch.set_rng_state"):
        _wall_collector(generator=True).load_state_dict(state)
    seeded = _wall_collector(generator=True)
    next(iter(seeded))
    seeded_state = seeded.state_dict()
    seeded.shutdown()
    with pytest.raises(ValueError, match=r"holds 'generator_state' .*this policy has generator=None"):
        _wall_collector(generator=False).load_state_dict(seeded_state)
    with pytest.raises(KeyError, match=r"no 'grouped_collector' entry"):
        _wall_collector().load_state_dict({key: value for key, value in state.items() if key != GROUPED_STATE_KEY})
