"""robosuite_env / robosuite_group_env: specs, reproducible reset seeds, success, GroupedCollector."""

import sys

import numpy as np
import pytest
import torch

pytest.importorskip("robosuite")
pytest.importorskip("h5py")  # robosuite.wrappers needs it

from torchrl.envs.utils import check_env_specs  # noqa: E402

from torchrl_tmpo.collectors.grouped_collector import GroupedCollector  # noqa: E402
from torchrl_tmpo.envs.robosuite_env import SUCCESS_KEY, robosuite_env, robosuite_group_env  # noqa: E402

import functools  # noqa: E402

from conftest import make_chunk_policy  # noqa: E402

HORIZON = 8
FLOW_STEPS = 2  # sampler transitions per query
_chunk_policy = functools.partial(make_chunk_policy, num_steps=FLOW_STEPS)

# One worker runs every test of this module: its module-scoped fixtures are built once (make test: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("robosuite_env")


@pytest.fixture(scope="module")
def env():
    env = robosuite_env("Lift", seed=0, horizon=HORIZON)
    yield env
    env.close()


@pytest.fixture(scope="module")
def twin():
    env = robosuite_env("Lift", seed=0, horizon=HORIZON)
    yield env
    env.close()


def _robosuite(env):
    """The robosuite MujocoEnv under the TorchRL env."""
    return env._env.robosuite_env


def _actions(num, seed=0):
    return torch.rand(num, 7, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def test_check_env_specs(env):
    check_env_specs(env)


def test_same_reset_seed_is_bitwise_identical_and_evolves_identically(env, twin):
    env.rollout(5)  # a history the reseeded reset must forget
    td, other = env.reset(seed=7), twin.reset(seed=7)
    assert torch.equal(td["observation"], other["observation"])
    assert np.array_equal(_robosuite(env).sim.get_state().flatten(), _robosuite(twin).sim.get_state().flatten())
    for action in _actions(6):
        td = env.step(td.set("action", action))
        other = twin.step(other.set("action", action))
        assert torch.equal(td["next", "observation"], other["next", "observation"])
        assert torch.equal(td["next", "reward"], other["next", "reward"])
        td, other = td["next"], other["next"]


def test_different_reset_seeds_differ(env):
    first = env.reset(seed=7)["observation"]
    assert not torch.equal(first, env.reset(seed=8)["observation"])
    assert torch.equal(first, env.reset(seed=7)["observation"])


def test_the_construction_seed_fixes_the_model_unless_hard_reset():
    # hard_reset=False keeps the model (Lift's cube size) of the construction seed ...
    soft = [robosuite_env(seed=s, horizon=HORIZON) for s in (0, 1)]
    assert not torch.equal(*(e.reset(seed=7)["observation"] for e in soft))
    # ... hard_reset=True rebuilds it from the reset seed.
    hard = [robosuite_env(seed=s, horizon=HORIZON, hard_reset=True) for s in (0, 1)]
    assert torch.equal(*(e.reset(seed=7)["observation"] for e in hard))
    for e in soft + hard:
        e.close()


def test_a_sampler_with_its_own_generator_is_reseeded_too():
    from robosuite.utils.placement_samplers import UniformRandomSampler

    def lift(sampler_seed):
        sampler = UniformRandomSampler("ObjectSampler", x_range=[-0.2, 0.2], y_range=[-0.2, 0.2],
                                       reference_pos=(0, 0, 0.8), z_offset=0.01,
                                       rng=np.random.default_rng(sampler_seed))
        return robosuite_env(seed=0, horizon=HORIZON, placement_initializer=sampler)

    envs = [lift(123), lift(456)]
    lone = _robosuite(envs[0])
    assert lone.placement_initializer.rng is not lone.rng  # not the env's generator
    assert torch.equal(*(e.reset(seed=7)["observation"] for e in envs))
    assert not torch.equal(envs[0].reset(seed=7)["observation"], envs[0].reset(seed=8)["observation"])
    for e in envs:
        e.close()


def test_success_entry_follows_check_success(env):
    td = env.reset(seed=0)
    assert td[SUCCESS_KEY].dtype == torch.bool and td[SUCCESS_KEY].shape == (1,) and not td[SUCCESS_KEY].any()
    td = env.step(td.set("action", torch.zeros(7)))
    assert not td["next", SUCCESS_KEY].any() and td["next", "reward"].item() == 0.0
    # Lift the cube 10 cm above the table: Lift succeeds above 4 cm, sparse reward 1.
    lift = _robosuite(env)
    joint = lift.cube.joints[0]
    qpos = lift.sim.data.get_joint_qpos(joint).copy()
    qpos[2] += 0.1
    lift.sim.data.set_joint_qpos(joint, qpos)
    lift.sim.forward()
    td = env.step(td["next"].set("action", torch.zeros(7)))
    assert td["next", SUCCESS_KEY].all() and td["next", "reward"].item() == 1.0


def test_the_horizon_truncates(env):
    td = env.rollout(HORIZON + 5)  # stops at the first done
    assert td.batch_size == (HORIZON,)
    assert td["next", "truncated"][-1].all() and td["next", "done"][-1].all()
    assert not td["next", "terminated"].any() and not td["next", "done"][:-1].any()



def test_grouped_collector_groups_share_resets(env):
    groups, size, seed = 2, 2, 5
    batched = robosuite_group_env(groups, size, horizon=HORIZON)
    observation_dim = batched.observation_spec["observation"].shape[-1]
    policy = _chunk_policy(observation_dim, batched.action_spec.shape[-1])
    collector = GroupedCollector(batched, policy, groups_per_batch=groups, group_size=size, max_steps=4,
                                 total_groups=groups, seed=seed)
    td = next(iter(collector))
    collector.shutdown()
    first = td["transitions", "cond", "observation"].reshape(groups, size, -1, FLOW_STEPS, observation_dim)
    first = first[:, :, 0, 0]  # query 0, sampler step 0
    assert torch.equal(first[:, 0], first[:, 1]) and not torch.equal(first[0, 0], first[1, 0])
    # Group g resets with seed + g, as a lone env does.
    assert torch.equal(first[0, 0], env.reset(seed=seed)["observation"])
    assert torch.equal(first[1, 0], env.reset(seed=seed + 1)["observation"])
    assert torch.equal(td["trajectories", "env_steps"], torch.full((groups, size), 4))


@pytest.mark.slow  # two robosuite worker processes (~30 s); make test-slow
def test_parallel_workers_reset_like_the_serial_env(env):
    batched = robosuite_group_env(1, 2, backend="parallel", horizon=HORIZON)
    try:
        td = batched.reset(list_of_kwargs=[{"seed": 3}, {"seed": 3}])
    finally:
        batched.close()
    expected = env.reset(seed=3)["observation"]
    assert torch.equal(td["observation"][0], expected) and torch.equal(td["observation"][1], expected)


def test_bad_input_raises(monkeypatch):
    with pytest.raises(ValueError, match="needs an integer seed"):
        robosuite_group_env(2, 2, seed=None)
    with pytest.raises(ValueError, match="without rendering"):
        robosuite_env(has_renderer=True)
    monkeypatch.setitem(sys.modules, "robosuite", None)  # import robosuite now raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'torchrl-tmpo\[robotics\]'"):
        robosuite_env()
