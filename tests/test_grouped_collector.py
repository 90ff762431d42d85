"""GroupedCollector: shared resets, chunk accounting, the group layout, recorded steps, episode rewards."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, GymEnv, SerialEnv

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors.grouped_collector import GroupedCollector
from torchrl_tmpo.modules import ActionChunkPolicy
from conftest import make_chunk_policy as _policy  # noqa: E402


class TerminatingEnv(EnvBase):
    """Terminates after ``3 + seed % 4`` steps; observation [step count, seed]."""

    def __init__(self):
        super().__init__(batch_size=[])
        self.observation_spec = Composite(observation=Unbounded(shape=(2,)))
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self._seed, self._count = 0, 0

    def _set_seed(self, seed):
        self._seed = int(seed or 0)

    def _reset(self, tensordict=None, seed=None, **kwargs):
        if seed is not None:
            self._seed = int(seed)
        self._count = 0
        return TensorDict({"observation": torch.tensor([0.0, float(self._seed)]),
                           "done": torch.tensor([False]), "terminated": torch.tensor([False])}, [])

    def _step(self, tensordict):
        self._count += 1
        done = self._count >= 3 + self._seed % 4
        return TensorDict({"observation": torch.tensor([float(self._count), float(self._seed)]),
                           "reward": -tensordict["action"].abs(), "done": torch.tensor([done]),
                           "terminated": torch.tensor([done])}, [])



def _collect(env_fn, groups=3, size=2, max_steps=7, seed=0, **kwargs):
    policy = _policy(kwargs.pop("observation_dim", 3), seed=seed)
    collector = GroupedCollector(SerialEnv(groups * size, env_fn), policy, groups_per_batch=groups, group_size=size,
                                 max_steps=max_steps, total_groups=groups, seed=seed, **kwargs)
    batches = list(collector)
    collector.shutdown()
    return batches, policy


def test_slots_of_a_group_share_the_reset_and_groups_differ():
    (td,), _ = _collect(lambda: GymEnv("Pendulum-v1"))
    first = td["transitions", "cond", "observation"].reshape(3, 2, -1, 2, 3)[:, :, 0, 0]  # query 0, step 0
    assert torch.equal(first[:, 0], first[:, 1])
    assert not torch.equal(first[0, 0], first[1, 0]) and not torch.equal(first[1, 0], first[2, 0])


def test_collection_is_reproducible_bit_for_bit():
    (first,), _ = _collect(lambda: GymEnv("Pendulum-v1"), seed=3)
    (second,), _ = _collect(lambda: GymEnv("Pendulum-v1"), seed=3)
    assert (first == second).all()


def test_chunk_accounting_masks_and_weights():
    (td,), policy = _collect(TerminatingEnv, groups=4, size=2, max_steps=5, observation_dim=2)
    steps = td["trajectories", "env_steps"]
    executed, valid = td["queries", "executed"], td["queries", "valid"]
    assert torch.equal(steps, executed.sum(-1))  # env steps = sum of executed prefixes
    # group g resets with seed g: episodes of 3 + g % 4 steps, capped by the budget of 5
    assert torch.equal(steps[:, 0], torch.tensor([3, 4, 5, 5]))
    # 3 steps with H' = 2: the second chunk ends after one step, inside the chunk
    assert td["trajectories", "ended_inside_chunk"][0].all() and not td["trajectories", "ended_inside_chunk"][1].any()
    num_queries = td["trajectories", "num_queries"]
    assert torch.equal(num_queries, valid.sum(-1)) and torch.equal(num_queries[:, 0], torch.tensor([2, 2, 3, 3]))
    assert (executed[~valid] == 0).all()  # padded queries execute nothing
    weight = td["trajectories", "path_weight"].reshape(*valid.shape, -1)
    expected = valid.float() / num_queries.unsqueeze(-1)
    torch.testing.assert_close(weight, expected.unsqueeze(-1).expand_as(weight))
    # The matching loss consumes the output unchanged; its gradient reaches the action expert.
    TrajectoryMatchingLoss(policy)(td)["loss_tm"].backward()
    assert all(p.grad is not None for p in policy.sampler.velocity_net.parameters())


def test_bad_input_raises():
    policy = _policy(3)
    with pytest.raises(ValueError, match="group_size must be an integer >= 2"):
        GroupedCollector(SerialEnv(3, lambda: GymEnv("Pendulum-v1")), policy, groups_per_batch=3, group_size=1,
                         max_steps=4)
    with pytest.raises(ValueError, match=r"env batch is \(4,\) but G x K = 3 x 2 needs \(6,\)"):
        GroupedCollector(SerialEnv(4, lambda: GymEnv("Pendulum-v1")), policy, groups_per_batch=3, group_size=2,
                         max_steps=4)
    with pytest.raises(ValueError, match="GymEnv cannot share resets"):
        GroupedCollector(GymEnv("Pendulum-v1"), policy, groups_per_batch=1, group_size=2, max_steps=4)


class ShortChunkPolicy(ActionChunkPolicy):
    """Writes a chunk one action shorter than its execute_horizon (a user policy's bug)."""

    def forward(self, tensordict):
        tensordict = super().forward(tensordict)
        return tensordict.set(self.action_key, tensordict.get(self.action_key)[:, :-1])


def test_a_chunk_shorter_than_the_executed_prefix_raises():
    base = _policy(2)
    policy = ShortChunkPolicy(base.sampler, execute_horizon=2)
    collector = GroupedCollector(SerialEnv(2, TerminatingEnv), policy, groups_per_batch=1, group_size=2, max_steps=4)
    with pytest.raises(ValueError, match=r"chunk of 1 actions .* execute_horizon H'=2"):
        next(iter(collector))
    collector.shutdown()


def test_recorded_steps_are_compacted_per_slot_and_feed_the_episode_reward():
    # TerminatingEnv: slots of group g end after 3 + g % 4 steps; the others wait meanwhile.
    seen = {}

    def episode_reward(rewards, mask, steps):
        seen["steps"] = steps
        return steps["observation"][..., 0].masked_fill(~mask, 0).amax(-1)  # the last step count

    (td,), _ = _collect(TerminatingEnv, groups=3, size=2, max_steps=6, observation_dim=2,
                        record_keys=["observation"], episode_reward=episode_reward)
    steps = td["steps"]
    lengths = td["trajectories", "env_steps"]
    assert torch.equal(lengths[:, 0], torch.tensor([3, 4, 5]))
    # Step l of a slot is its l-th executed step: the step counter reads l + 1, then zeros.
    counter = steps["observation"][..., 0]
    expected = torch.arange(1, 7).float().expand_as(counter) * steps["valid"]
    assert torch.equal(counter, expected) and torch.equal(steps["valid"].sum(-1), lengths)
    assert torch.equal(td["trajectories", "episode_reward"], lengths.float())
    assert torch.equal(td["trajectories", "observation"][..., 0], lengths.float())
    assert seen["steps"].batch_size == (6, 6)


def test_success_efficiency_reward_from_recorded_success():
    from torchrl_tmpo.rewards import SuccessEfficiencyReward
    from torchrl_tmpo.tasks import WallDetourEnv

    env = WallDetourEnv(4, max_steps=30)
    policy = _policy(2, action_dim=2)
    collector = GroupedCollector(env, policy, groups_per_batch=2, group_size=2, max_steps=30, total_groups=2,
                                 record_keys=["success"], episode_reward=SuccessEfficiencyReward())
    td = next(iter(collector))
    success = td["steps", "success"].squeeze(-1) & td["steps", "valid"]
    first = torch.where(success.any(-1), success.long().argmax(-1) + 1, 30)
    expected = success.any(-1).float() * (0.9 + 0.1 * (1 - first.float() / 30))
    torch.testing.assert_close(td["trajectories", "episode_reward"], expected)
    with pytest.raises(KeyError, match="record_keys"):
        SuccessEfficiencyReward()(torch.zeros(1, 2), torch.ones(1, 2, dtype=torch.bool), TensorDict({}, [1, 2]))


def test_missing_record_key_is_named():
    policy = _policy(2)
    collector = GroupedCollector(SerialEnv(2, TerminatingEnv), policy, groups_per_batch=1, group_size=2, max_steps=4,
                                 record_keys=["not_there"])
    with pytest.raises(KeyError, match="not_there"):
        next(iter(collector))
    collector.shutdown()


def test_pointmaze_groups_share_resets():
    from torchrl_tmpo.envs import HAS_GYMNASIUM_ROBOTICS, grouped_env, pointmaze_env

    if not HAS_GYMNASIUM_ROBOTICS:
        pytest.skip("gymnasium-robotics is not installed")
    env = grouped_env(pointmaze_env, num_groups=2, group_size=2)
    policy = _policy(4, seed=1, action_dim=2)
    collector = GroupedCollector(env, policy, groups_per_batch=2, group_size=2, max_steps=4, total_groups=2, seed=5)
    td = next(iter(collector))
    collector.shutdown()
    first = td["transitions", "cond", "observation"].reshape(2, 2, -1, 2, 4)[:, :, 0, 0]
    assert torch.equal(first[:, 0], first[:, 1]) and not torch.equal(first[0, 0], first[1, 0])
    assert torch.equal(td["trajectories", "env_steps"], torch.full((2, 2), 4))


class FailingEnv(TerminatingEnv):
    """Raises on its second step when reset with seed 1."""

    def _step(self, tensordict):
        if self._seed == 1 and self._count == 1:
            raise ValueError("simulator exploded")
        return super()._step(tensordict)


@pytest.mark.parametrize("backend", ["serial", "parallel"])
def test_an_env_error_names_the_slot_and_leaves_no_worker(backend):
    import multiprocessing

    from torchrl_tmpo.envs import grouped_env

    env = grouped_env(FailingEnv, num_groups=2, group_size=2, backend=backend)
    collector = GroupedCollector(env, _policy(2), groups_per_batch=2, group_size=2, max_steps=6, total_groups=2)
    # SerialEnv re-raises the slot's own error; for ParallelEnv, whose failed worker (one per slot)
    # only prints it, the collector adds the slot's reported error to TorchRL's "worker i dead".
    with pytest.raises(RuntimeError, match=r"slot [23] raised during a step: ValueError\('simulator exploded'\)"):
        next(iter(collector))
    assert not [p for p in multiprocessing.active_children() if p.is_alive()]


def _pendulum_groups():
    from torchrl_tmpo.envs import grouped_env

    return grouped_env(lambda: GymEnv("Pendulum-v1"), num_groups=2, group_size=2)


def test_works_as_the_collector_class_of_multi_sync_collector():
    import functools

    from torchrl.collectors import MultiSyncCollector

    policy = _policy(3)
    policy.generator = None  # the global-RNG noise path (a policy with a generator is tested below)
    collector = MultiSyncCollector(
        [_pendulum_groups, _pendulum_groups], policy,
        collector_class=functools.partial(GroupedCollector, groups_per_batch=2, group_size=2, max_steps=4),
        # Frames are trajectory groups: a batch is 2 workers x 2 groups, 12 groups are 3 batches.
        frames_per_batch=4, total_frames=12, cat_results=0, use_buffers=True,
    )
    batches = [batch.clone() for batch in collector]
    collector.shutdown()
    assert len(batches) == 3 and all(batch.batch_size == (4,) for batch in batches)  # 2 workers x 2 groups
    for batch in batches:
        first = batch["transitions", "cond", "observation"].reshape(4, 2, -1, 2, 3)[:, :, 0, 0]
        assert torch.equal(first[:, 0], first[:, 1])  # a group never spans workers
    assert not torch.equal(batches[0]["trajectories", "episode_reward"], batches[1]["trajectories", "episode_reward"])
    # Workers reset from different seeds: no group is collected twice.
    starts = torch.cat([batch["transitions", "cond", "observation"].reshape(4, 2, -1, 2, 3)[:, 0, 0, 0]
                        for batch in batches])
    assert len({tuple(row.tolist()) for row in starts}) == len(starts)


def test_a_policy_with_a_noise_generator_pickles_and_draws_the_same_noise():
    import pickle

    policy = _policy(3)
    policy.generator.manual_seed(7)
    copied = pickle.loads(pickle.dumps(policy))
    assert torch.equal(copied.generator.get_state(), policy.generator.get_state())
    assert torch.equal(torch.randn(4, generator=copied.generator), torch.randn(4, generator=policy.generator))


def test_workers_reseed_their_copy_of_the_noise_generator_from_their_reset_seed():
    import copy

    from torchrl_tmpo.collectors.grouped_collector import WORKER_SEED_STRIDE

    policy = _policy(3)
    policy.generator.manual_seed(7)
    original = policy.generator.get_state()
    states = []
    for worker in (0, 1, 2):
        collector = GroupedCollector(_pendulum_groups(), copy.deepcopy(policy), groups_per_batch=2, group_size=2,
                                     max_steps=4, seed=5, worker_idx=worker)
        states.append(collector.chunk_policy.generator.get_state())
        assert collector.seed == 5 + worker * WORKER_SEED_STRIDE
        if worker:
            expected = torch.Generator().manual_seed(5 + worker * WORKER_SEED_STRIDE).get_state()
            assert torch.equal(states[-1], expected)
        collector.shutdown()
    assert torch.equal(states[0], original)  # worker 0 keeps the policy's own stream
    assert not torch.equal(states[1], states[2]) and not torch.equal(states[0], states[1])


def test_multi_sync_collector_takes_a_policy_with_a_noise_generator():
    import functools

    from torchrl.collectors import MultiSyncCollector

    collector = MultiSyncCollector(
        [_pendulum_groups, _pendulum_groups], _policy(3),
        collector_class=functools.partial(GroupedCollector, groups_per_batch=2, group_size=2, max_steps=4),
        frames_per_batch=4, total_frames=8, cat_results=0, use_buffers=True,
    )
    try:
        batches = [batch.clone() for batch in collector]
        state = collector.state_dict()
    finally:
        collector.shutdown()
    assert len(batches) == 2 and all(batch.batch_size == (4,) for batch in batches)
    generators = [state[f"worker{w}"]["generator"] for w in (0, 1)]
    assert not torch.equal(torch.as_tensor(generators[0]), torch.as_tensor(generators[1]))
