"""tanh_normal_mlp_actor: the examples' TorchRL actor, normalizing its own observations; its KL and entropy."""

import math
import tempfile
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch.distributions import Normal, kl_divergence
from torchrl.envs import ObservationNorm
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

from torchrl_tmpo.modules import ObservationNormalization, episode_kl, pre_tanh_normal, tanh_normal_mlp_actor
from torchrl_tmpo.trainers import load_policy, save_policy

OBSERVATIONS, ACTIONS = 5, 3
LOC = [0.5, -1.0, 2.0, 0.0, 3.0]
SCALE = [2.0, 0.5, 1.5, 1.0, 4.0]


def _mode(actor, observation):
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(TensorDict({"observation": observation}, observation.shape[:-1]))["action"]


def _constant_actor(loc, scale_logit, seed=0):
    """An actor whose pre-tanh Normal is the same at every observation (last layer: zero weights, given bias)."""
    torch.manual_seed(seed)
    actor = tanh_normal_mlp_actor(OBSERVATIONS, ACTIONS, [8])
    last = [module for module in actor.modules() if isinstance(module, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([*loc, *scale_logit]))
    return actor


def test_the_actor_is_a_torchrl_tanh_normal_probabilistic_actor():
    actor = tanh_normal_mlp_actor(OBSERVATIONS, ACTIONS, [16, 16])
    assert isinstance(actor, ProbabilisticActor)
    td = actor(TensorDict({"observation": torch.randn(7, OBSERVATIONS)}, [7]))
    assert td["action"].shape == (7, ACTIONS) and td["loc"].shape == td["scale"].shape == (7, ACTIONS)
    assert isinstance(actor.get_dist(td), TanhNormal) and bool((td["action"].abs() <= 1).all())
    assert "action_log_prob" in td.keys()


def test_building_draws_the_same_initial_weights_as_the_plain_mlp():
    torch.manual_seed(3)
    actor = tanh_normal_mlp_actor(OBSERVATIONS, ACTIONS, [16, 16])
    after_actor = torch.rand(())
    torch.manual_seed(3)
    mlp = MLP(in_features=OBSERVATIONS, out_features=2 * ACTIONS, num_cells=[16, 16], activation_class=torch.nn.Tanh)
    assert torch.equal(after_actor, torch.rand(()))  # nothing else drawn
    mlp_state = mlp.state_dict()
    actor_mlp = {key.split("module.0.module.1.", 1)[1]: value for key, value in actor.state_dict().items()
                 if key.startswith("module.0.module.1.")}
    assert actor_mlp.keys() == mlp_state.keys()
    assert all(torch.equal(actor_mlp[key], mlp_state[key]) for key in mlp_state)


def test_normalizing_inside_equals_torchrls_observation_norm_bit_for_bit():
    torch.manual_seed(0)
    raw = torch.randn(64, OBSERVATIONS) * 3 + 1
    norm = ObservationNorm(loc=torch.tensor(LOC), scale=torch.tensor(SCALE), in_keys=["observation"],
                           standard_normal=True)
    normalized = norm(TensorDict({"observation": raw.clone()}, [64]))["observation"]
    behind_env = tanh_normal_mlp_actor(OBSERVATIONS, ACTIONS, [16])  # identity normalization, the env normalizes
    inside = tanh_normal_mlp_actor(OBSERVATIONS, ACTIONS, [16], observation_loc=LOC, observation_scale=SCALE)
    inside.load_state_dict({**behind_env.state_dict(), **{k: v for k, v in inside.state_dict().items()
                                                          if k.endswith((".loc", ".scale"))}})
    assert torch.equal(_mode(inside, raw), _mode(behind_env, normalized))
    torch.testing.assert_close(pre_tanh_normal(inside, raw).scale, pre_tanh_normal(behind_env, normalized).scale,
                               rtol=0, atol=0)


def test_a_saved_actor_loads_with_its_normalization_and_acts_alike():
    actor = tanh_normal_mlp_actor(OBSERVATIONS, ACTIONS, [16], observation_loc=LOC, observation_scale=SCALE)
    config = {"observation_dim": OBSERVATIONS, "action_dim": ACTIONS, "num_cells": [16], "observation_loc": LOC,
              "observation_scale": SCALE}
    folder = save_policy(Path(tempfile.mkdtemp()) / "actor", actor,
                         builder="torchrl_tmpo.modules:tanh_normal_mlp_actor", config=config)
    loaded = load_policy(folder)
    observation = torch.randn(9, OBSERVATIONS)
    assert torch.equal(_mode(loaded, observation), _mode(actor, observation))
    norm = next(module for module in loaded.modules() if isinstance(module, ObservationNormalization))
    assert norm.loc.tolist() == LOC and norm.scale.tolist() == SCALE


def test_kl_of_a_policy_to_itself_is_zero():
    actor = tanh_normal_mlp_actor(OBSERVATIONS, ACTIONS, [16])
    assert torch.equal(episode_kl(actor, actor, torch.randn(4, 6, OBSERVATIONS)), torch.zeros(4))


def test_episode_kl_is_the_closed_form_gaussian_kl_summed_over_steps_and_dims():
    first = _constant_actor([0.3, -0.2, 1.0], [0.5, -1.0, 0.0])
    second = _constant_actor([0.0, 0.4, 1.0], [0.0, 0.2, 0.7], seed=1)
    observation = torch.randn(2, 7, OBSERVATIONS)  # 2 episodes of T = 7 steps
    td = TensorDict({"observation": observation}, [2, 7])
    p, q = first(td.clone()), second(td.clone())  # the actors' own loc / scale
    loc_p, scale_p, loc_q, scale_q = p["loc"][0, 0], p["scale"][0, 0], q["loc"][0, 0], q["scale"][0, 0]
    assert torch.equal(p["loc"], loc_p.expand(2, 7, ACTIONS))  # constant: a closed-form case
    by_hand = (torch.log(scale_q / scale_p) + (scale_p**2 + (loc_p - loc_q) ** 2) / (2 * scale_q**2) - 0.5).sum()
    reference = kl_divergence(Normal(loc_p, scale_p), Normal(loc_q, scale_q)).sum()
    torch.testing.assert_close(by_hand, reference)
    torch.testing.assert_close(episode_kl(first, second, observation), (7 * reference).expand(2))
    assert bool((episode_kl(second, first, observation) > 0).all())


def test_the_pre_tanh_entropy_is_the_normals():
    actor = _constant_actor([0.1, 0.2, 0.3], [0.0, 1.0, -1.0])
    normal = pre_tanh_normal(actor, torch.randn(3, OBSERVATIONS))
    expected = (0.5 * torch.log(2 * math.pi * math.e * normal.scale**2)).sum(-1)
    torch.testing.assert_close(normal.entropy().sum(-1), expected)


@pytest.mark.parametrize("kwargs, message", [
    ({"observation_loc": [0.0] * 4}, r"observation_loc must hold observation_dim = 5 values, got 4"),
    ({"observation_scale": [1.0, 1.0, 0.0, 1.0, 1.0]}, r"observation scale must be finite and > 0"),
    ({"observation_dim": 0}, r"observation_dim"),
    ({"num_cells": [16, 0]}, r"num_cells"),
])
def test_bad_arguments_are_named(kwargs, message):
    arguments = {"observation_dim": OBSERVATIONS, "action_dim": ACTIONS, "num_cells": [16], **kwargs}
    with pytest.raises(ValueError, match=message):
        tanh_normal_mlp_actor(**arguments)
