"""GymnasiumGroupEnv and the MetaWorld adapter, checked against plain gymnasium envs."""

import functools

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.pendulum import PendulumEnv
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import MultiAction
from torchrl.envs.utils import check_env_specs

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.envs.gymnasium_group_env import GymnasiumGroupEnv
from torchrl_tmpo.envs.shared_reset import HAS_GYMNASIUM_ROBOTICS, register_gymnasium_robotics
from conftest import make_chunk_policy as _policy  # noqa: E402

needs_robotics = pytest.mark.skipif(not HAS_GYMNASIUM_ROBOTICS, reason="gymnasium-robotics is not installed")
if HAS_GYMNASIUM_ROBOTICS:  # registered on first use, not on import: these tests make the envs by name
    register_gymnasium_robotics()
PENDULUM = functools.partial(gymnasium.make, "Pendulum-v1")
POINTMAZE = functools.partial(gymnasium.make, "PointMaze_UMaze-v3")


class CountdownEnv(gymnasium.Env):
    """Terminates (with ``is_success``) after ``2 + seed % 3`` steps; observation [count, seed]."""

    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self):
        self.calls = {"reset": 0, "step": 0}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.calls["reset"] += 1
        self.episode_seed = seed if seed is not None else int(self.np_random.integers(1000))
        self.count = 0
        return np.array([0.0, self.episode_seed]), {}

    def step(self, action):
        self.calls["step"] += 1
        self.count += 1
        done = self.count >= 2 + self.episode_seed % 3
        return np.array([self.count, self.episode_seed], dtype=np.float64), float(action[0]), done, False, {
            "is_success": done}


class FailingEnv(CountdownEnv):
    def step(self, action):
        if self.episode_seed == 1:
            raise ValueError("simulator exploded")
        return super().step(action)


class CountingPendulum(PendulumEnv):
    """The classic-control pendulum (no wrappers), counting its resets."""

    resets = 0

    def reset(self, *, seed=None, options=None):
        self.resets += 1
        return super().reset(seed=seed, options=options)


def _pendulum_state(env):
    return env.unwrapped.state.copy()


def _set_pendulum_state(env, state):
    env.unwrapped.state = state.copy()


def _pendulum_observation(env):
    return env.unwrapped._get_obs()


def _seeds(*seeds):
    return TensorDict({GymnasiumGroupEnv.group_seed_key: torch.tensor(seeds)}, [len(seeds)])



def _observations(observation, keys):
    return {key: observation[key] for key in keys} if isinstance(observation, dict) else {"observation": observation}


@pytest.mark.parametrize("make_env", [PENDULUM, pytest.param(POINTMAZE, marks=needs_robotics)],
                         ids=["pendulum", "pointmaze"])
def test_matches_plain_gymnasium_envs_bit_for_bit(make_env):
    seeds, steps = (3, 3, 7, 11), 12
    env = GymnasiumGroupEnv(make_env, len(seeds))
    plain = [make_env() for _ in seeds]
    keys = [key for key in env.observation_spec.keys() if key != "success"]
    td = env.reset(_seeds(*seeds))
    expected = [_observations(e.reset(seed=s)[0], keys) for e, s in zip(plain, seeds)]
    generator = torch.Generator().manual_seed(0)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    for step in range(steps + 1):
        for slot, observation in enumerate(expected):
            for key, value in observation.items():
                assert torch.equal(td[key][slot], torch.from_numpy(np.asarray(value))), (step, slot, key)
        if step == steps:
            break
        action = low + (high - low) * torch.rand(low.shape, generator=generator)
        td = env.step(td.set("action", action))
        expected = []
        for slot, e in enumerate(plain):
            observation, reward, terminated, truncated, _ = e.step(action[slot].numpy())
            expected.append(_observations(observation, keys))
            assert td["next", "reward"][slot].item() == reward  # float64: exact
            assert td["next", "terminated"][slot].item() == terminated
            assert td["next", "truncated"][slot].item() == truncated
        td = td["next"].clone()
    env.close()


@pytest.mark.parametrize("share", ["seed", "clone"])
def test_equal_group_seeds_share_the_reset_and_distinct_seeds_differ(share):
    clone = dict(get_state=_pendulum_state, set_state=_set_pendulum_state, get_observation=_pendulum_observation)
    env = GymnasiumGroupEnv(CountingPendulum, 5, share=share, **(clone if share == "clone" else {}))
    env.reset(_seeds(0, 1, 2, 3, 4))  # give every slot another episode first
    env.step(TensorDict({"action": torch.rand(5, 1)}, [5]))
    resets_before = [e.resets for e in env.envs]
    obs = env.reset(_seeds(3, 3, 3, 8, 8))["observation"]
    assert torch.equal(obs[0], obs[1]) and torch.equal(obs[0], obs[2]) and torch.equal(obs[3], obs[4])
    assert not torch.equal(obs[0], obs[3])
    plain = PendulumEnv()
    assert torch.equal(obs[0], torch.from_numpy(plain.reset(seed=3)[0]))
    resets = [e.resets - before for e, before in zip(env.envs, resets_before)]
    # clone: one reset per distinct seed, its first slot; the others get the state.
    assert resets == ([1, 1, 1, 1, 1] if share == "seed" else [1, 0, 0, 1, 0])
    # Identical actions afterwards: identical trajectories, equal to the plain env's.
    for _ in range(5):
        action = torch.rand(1)
        out = env.step(TensorDict({"action": action.expand(5, 1).clone()}, [5]))["next"]
        expected = torch.from_numpy(plain.step(action.numpy())[0])
        assert all(torch.equal(out["observation"][slot], expected) for slot in range(3))
        assert torch.equal(out["reward"][0], out["reward"][2])
    env.close()


def test_a_reset_without_seeds_and_set_seed():
    env = GymnasiumGroupEnv(PENDULUM, 3)
    obs = env.reset()["observation"]  # seed None: each slot its own random stream
    assert not torch.equal(obs[0], obs[1])
    env.set_seed(10)  # the next unseeded reset: slot i with 10 + i
    obs = env.reset()["observation"]
    for slot in range(3):
        assert torch.equal(obs[slot], torch.from_numpy(PENDULUM().reset(seed=10 + slot)[0]))
    assert not torch.equal(env.reset()["observation"], obs)  # once only


def test_partial_steps_leave_masked_out_slots_unchanged():
    env = GymnasiumGroupEnv(CountdownEnv, 4)
    td = env.reset(_seeds(0, 0, 1, 1))  # episodes of 2, 2, 3, 3 steps
    td["action"] = torch.full((4, 1), 0.5)
    td = env.step(td)["next"].clone()  # all step: count 1
    td["action"] = torch.full((4, 1), 0.5)
    td["_step"] = torch.tensor([True, False, True, False])
    out = env.step(td)["next"]
    assert [e.calls["step"] for e in env.envs] == [2, 1, 2, 1]  # masked-out envs are not stepped
    assert out["observation"][:, 0].tolist() == [2.0, 1.0, 2.0, 1.0]
    assert torch.equal(out["observation"][[1, 3]], td["observation"][[1, 3]])
    assert out["reward"].flatten().tolist() == [0.5, 0.0, 0.5, 0.0]
    assert out["done"].flatten().tolist() == [True, False, False, False]
    assert out["success"].flatten().tolist() == [True, False, False, False]  # info["is_success"]
    # A finished slot that waits keeps its done and success flags.
    td = out.clone().set("action", torch.full((4, 1), 0.5)).set("_step", torch.tensor([False, True, True, True]))
    out = env.step(td)["next"]
    assert out["done"].flatten().tolist() == [True, True, True, False]
    assert out["success"].flatten().tolist() == [True, True, True, False]
    assert out["reward"].flatten().tolist() == [0.0, 0.5, 0.5, 0.5]
    # A "_reset" mask resets only its slots.
    reset = env.reset(out.clone().set("_reset", torch.tensor([[True], [True], [False], [False]])))
    assert reset["observation"][:, 0].tolist() == [0.0, 0.0, 3.0, 2.0]
    assert [e.calls["reset"] for e in env.envs] == [2, 2, 1, 1]


@pytest.mark.parametrize("make_env", [PENDULUM, CountdownEnv,
                                      pytest.param(POINTMAZE, marks=needs_robotics),
                                      pytest.param(functools.partial(gymnasium.make, "FetchReach-v4"),
                                                   marks=needs_robotics)],
                         ids=["pendulum", "countdown", "pointmaze", "fetch_reach"])
def test_check_env_specs(make_env):
    env = GymnasiumGroupEnv(make_env, 3)
    check_env_specs(env, seed=0)
    if make_env is not PENDULUM and make_env is not CountdownEnv:
        assert set(env.observation_spec.keys()) == {"observation", "achieved_goal", "desired_goal", "success"}
    env.close()


def test_an_env_error_names_the_slot():
    env = GymnasiumGroupEnv(FailingEnv, 4)
    td = env.reset(_seeds(0, 0, 1, 1)).set("action", torch.zeros(4, 1))
    with pytest.raises(RuntimeError, match="the env of slot 2 raised during a step") as info:
        env.step(td)
    assert isinstance(info.value.__cause__, ValueError) and "simulator exploded" in str(info.value.__cause__)


def test_bad_input_raises():
    env = GymnasiumGroupEnv(PENDULUM, 2)
    td = env.reset()
    with pytest.raises(ValueError, match=r"'action' of shape \(2, 1\), got shape \(2, 3\)"):
        env.step(td.set("action", torch.zeros(2, 3)))
    with pytest.raises(ValueError, match="'group_seed' must hold one integer seed per slot"):
        env.reset(TensorDict({"group_seed": torch.zeros(2)}, [2]))
    with pytest.raises(ValueError, match="share must be one of"):
        GymnasiumGroupEnv(PENDULUM, 2, share="copy")
    with pytest.raises(ValueError, match=r"share='clone' needs .*missing \['set_state', 'get_observation'\]"):
        GymnasiumGroupEnv(PENDULUM, 2, share="clone", get_state=_pendulum_state)
    with pytest.raises(TypeError, match="the action space is Discrete"):
        GymnasiumGroupEnv(functools.partial(gymnasium.make, "CartPole-v1"), 2)


def test_the_stock_collector_with_multi_action_auto_resets_finished_slots():
    env = TransformedEnv(GymnasiumGroupEnv(CountdownEnv, 4), MultiAction())
    collector = Collector(env, _policy(2, 1), frames_per_batch=12, total_frames=12)
    batch = next(iter(collector))
    collector.shutdown()
    # Episodes of 2-4 steps and chunks of 2: every slot finished and was reset inside the batch.
    assert batch["next", "done"].any(-1).any(-1).all()
    assert (batch["observation"][..., 0] == 0).sum() > 4


@needs_robotics
def test_grouped_collector_on_pointmaze():
    env = GymnasiumGroupEnv(POINTMAZE, 4)
    policy = _policy(4, 2)
    collector = GroupedCollector(env, policy, groups_per_batch=2, group_size=2, max_steps=6, total_groups=2, seed=5)
    td = next(iter(collector))
    collector.shutdown()
    first = td["transitions", "cond", "observation"].reshape(2, 2, -1, 2, 4)[:, :, 0, 0]  # query 0, step 0
    assert torch.equal(first[:, 0], first[:, 1]) and not torch.equal(first[0, 0], first[1, 0])
    assert torch.equal(first[0, 0], torch.from_numpy(POINTMAZE().reset(seed=5)[0]["observation"]).float())
    assert torch.equal(td["trajectories", "env_steps"], torch.full((2, 2), 6))
    # The float64 rewards flow into the matching loss.
    TrajectoryMatchingLoss(policy)(td)["loss_tm"].backward()


# ----------------------------------------------------------------------------- MetaWorld


@pytest.fixture(scope="module")
def metaworld_env():
    pytest.importorskip("metaworld")
    from torchrl_tmpo.envs.metaworld_env import MetaWorldEnvFactory, metaworld_group_env

    return metaworld_group_env, MetaWorldEnvFactory


# reach: the plain case; pick-place: rewards read views of the simulator's arrays;
# dial-turn: the reset observation reads poses that are stale w.r.t. the state.
@pytest.mark.parametrize("task", ["reach-v3", "pick-place-v3", "dial-turn-v3"])
def test_metaworld_clone_starts_and_evolves_like_a_plain_env(metaworld_env, task):
    metaworld_group_env, MetaWorldEnvFactory = metaworld_env
    env = metaworld_group_env(task, num_groups=2, group_size=2)
    generator = torch.Generator().manual_seed(0)
    env.reset(_seeds(10, 11, 12, 13))  # the clone targets hold another episode first
    for _ in range(3):
        env.step(TensorDict({"action": torch.rand(4, 4, generator=generator) * 2 - 1}, [4]))
    obs = env.reset(_seeds(5, 5, 6, 6))["observation"]
    plain = MetaWorldEnvFactory(task)()
    expected = torch.from_numpy(plain.reset(seed=5)[0])
    assert torch.equal(obs[0], expected) and torch.equal(obs[1], expected) and torch.equal(obs[2], obs[3])
    assert not torch.equal(obs[0, -3:], obs[2, -3:])  # another goal
    for _ in range(15):
        action = torch.rand(2, 4, generator=generator) * 2 - 1
        out = env.step(TensorDict({"action": action.repeat_interleave(2, 0)}, [4]))["next"]
        observation, reward, *_ = plain.step(action[0].numpy())
        for slot in (0, 1):
            assert torch.equal(out["observation"][slot], torch.from_numpy(observation))
            assert out["reward"][slot].item() == reward
        assert torch.equal(out["observation"][2], out["observation"][3])
        assert torch.equal(out["reward"][2], out["reward"][3])
    env.close()


def test_metaworld_mt1_variants_specs_and_expert(metaworld_env):
    from torchrl_tmpo.envs.metaworld_env import metaworld_expert_policy

    metaworld_group_env, _ = metaworld_env
    env = metaworld_group_env("reach-v3", num_groups=2, group_size=2, mt1_seed=0, max_episode_steps=60,
                              terminate_on_success=True)
    check_env_specs(env, seed=0)
    goals = env.reset(_seeds(0, 50, 1, 1))["observation"][:, -3:]
    assert torch.equal(goals[0], goals[1]) and not torch.equal(goals[0], goals[2])  # MT1 goal s % 50
    rollout = env.rollout(60, metaworld_expert_policy("reach-v3"), tensordict=env.reset(_seeds(0, 0, 1, 1)),
                          auto_reset=False, break_when_any_done=False)
    success, terminated = rollout["next", "success"].squeeze(-1), rollout["next", "terminated"].squeeze(-1)
    assert success.any(1).all()  # the scripted expert reaches every goal, and that ends the episode
    assert torch.equal(success.float().argmax(1), terminated.float().argmax(1))
    env.close()


def test_grouped_collector_on_metaworld(metaworld_env):
    metaworld_group_env, _ = metaworld_env
    env = metaworld_group_env("reach-v3", num_groups=2, group_size=2, max_episode_steps=3)
    collector = GroupedCollector(env, _policy(39, 4), groups_per_batch=2, group_size=2, max_steps=4, total_groups=2)
    td = next(iter(collector))
    collector.shutdown()
    first = td["transitions", "cond", "observation"].reshape(2, 2, -1, 2, 39)[:, :, 0, 0]
    assert torch.equal(first[:, 0], first[:, 1]) and not torch.equal(first[0, 0], first[1, 0])
    assert torch.equal(td["trajectories", "env_steps"], torch.full((2, 2), 3))  # truncated by max_episode_steps


def test_one_builder_per_slot_runs_different_envs_in_one_batch_and_refuses_mismatched_spaces():
    """A sequence of builders: slot i is built by builder i (here two gravities of Pendulum); the slots
    still share resets by group seed, and then diverge as their own dynamics say."""
    import functools

    import gymnasium

    low_gravity, earth = (functools.partial(gymnasium.make, "Pendulum-v1", g=g) for g in (1.0, 9.81))
    env = GymnasiumGroupEnv([low_gravity, low_gravity, earth, earth], 4)
    td = env.reset(TensorDict({env.group_seed_key: torch.tensor([3, 3, 3, 3])}, [4]))
    assert all(torch.equal(td["observation"][0], td["observation"][slot]) for slot in range(4))
    td["action"] = torch.zeros(4, 1)
    after = env.step(td)["next", "observation"]
    reference = gymnasium.make("Pendulum-v1", g=9.81)
    reference.reset(seed=3)
    expected, *_ = reference.step(np.zeros(1, dtype=np.float32))
    assert torch.equal(after[2], torch.as_tensor(expected, dtype=after.dtype)) and torch.equal(after[2], after[3])
    assert torch.equal(after[0], after[1]) and not torch.equal(after[0], after[2])
    env.close(), reference.close()
    with pytest.raises(ValueError, match="slot 1 has observation_space"):
        GymnasiumGroupEnv([earth, functools.partial(gymnasium.make, "CartPole-v1")], 2)
    with pytest.raises(ValueError, match=r"sequence of num_envs \(3\) callables, got 2"):
        GymnasiumGroupEnv([earth, earth], 3)
