"""The library builders that saved policies name: save_policy -> load_policy gives the same policy, bit for bit."""

import json

import pytest
import torch
from tensordict import TensorDict

from torchrl_tmpo.modules import CHUNK_POLICY_KERNELS, ChunkVelocity, chunk_flow_policy
from torchrl_tmpo.toys import TOY_FLOW_KERNELS, toy_flow_policy
from torchrl_tmpo.trainers import load_policy, save_policy
from torchrl_tmpo.trainers.saved_policy import POLICY_FILE


def _same_state(first: torch.nn.Module, second: torch.nn.Module) -> bool:
    a, b = first.state_dict(), second.state_dict()
    return a.keys() == b.keys() and all(torch.equal(a[key], b[key]) for key in a)


@pytest.mark.parametrize("kernel", CHUNK_POLICY_KERNELS)
def test_a_saved_chunk_policy_loads_with_its_weights_normalization_and_acts_identically(tmp_path, kernel):
    config = {"horizon": 4, "action_dim": 2, "observation_dim": 3, "execute_horizon": 2, "hidden": 16,
              "kernel": kernel, "noise_level": 0.5, "flow_steps": 3, "seed": 1}
    torch.manual_seed(0)
    policy = chunk_flow_policy(**config)
    net = policy.sampler.velocity_net
    net.set_observation_normalization(torch.randn(50, 3) * 4.0 + 2.0)  # buffers of the state_dict
    folder = save_policy(tmp_path / "policy", policy, builder="torchrl_tmpo.modules:chunk_flow_policy",
                         config=config, metadata={"method": "test", "seed": 1})
    loaded = load_policy(folder)
    assert _same_state(policy, loaded) and loaded.saved_metadata == {"method": "test", "seed": 1}
    assert torch.equal(loaded.sampler.velocity_net.observation_loc, net.observation_loc)
    assert not torch.equal(net.observation_scale, torch.ones(3))
    if kernel == "flow_noise":  # the learned noise head travels with the weights
        assert any(name.startswith("sampler.kernel.noise_head") for name in loaded.state_dict())
    observation = torch.randn(5, 3)
    actions = []
    for module in (policy.eval(), loaded):
        module.generator = torch.Generator().manual_seed(7)
        td = module(TensorDict({"observation": observation}, [5]))
        assert td["action"].shape == (5, 2, 2) and td["vla_action", "chunk"].shape == (5, 4, 2)
        actions.append(td["vla_action", "chunk"])
    assert torch.equal(*actions)


def test_a_chunk_policy_with_a_nested_observation_key_round_trips_through_json(tmp_path):
    config = {"horizon": 2, "action_dim": 1, "observation_dim": 2, "execute_horizon": 1, "hidden": 8,
              "observation_key": ["agent", "observation"]}  # JSON's form of ("agent", "observation")
    policy = chunk_flow_policy(**config)
    assert policy.observation_key == ("agent", "observation")
    folder = save_policy(tmp_path / "nested", policy, builder="torchrl_tmpo.modules:chunk_flow_policy", config=config)
    assert json.loads((folder / POLICY_FILE).read_text())["config"]["observation_key"] == ["agent", "observation"]
    loaded = load_policy(folder)
    td = loaded(TensorDict({("agent", "observation"): torch.zeros(3, 2)}, [3]))
    assert td["action"].shape == (3, 1, 1) and loaded.generator is None


def test_chunk_flow_policy_uses_a_given_velocity_net_and_names_a_mismatch():
    net = ChunkVelocity(4, 2, observation_dim=3, hidden=8)
    assert chunk_flow_policy(4, 2, 3, execute_horizon=2, velocity_net=net).sampler.velocity_net is net
    with pytest.raises(ValueError, match="observation_dim=3, but the policy is built with observation_dim=5"):
        chunk_flow_policy(4, 2, 5, execute_horizon=2, velocity_net=net)
    with pytest.raises(ValueError, match=r"kernel must be one of \('flow_sde', 'flow_noise'\), got 'ddim'"):
        chunk_flow_policy(4, 2, 3, execute_horizon=2, kernel="ddim")
    with pytest.raises(ValueError, match="horizon"):
        chunk_flow_policy(0, 2, 3, execute_horizon=1)


@pytest.mark.parametrize("kernel", TOY_FLOW_KERNELS)
def test_a_saved_toy_flow_policy_loads_and_samples_identically(tmp_path, kernel):
    config = {"event_dim": 2, "hidden": 16, "kernel": kernel, "noise_level": 0.7, "num_steps": 4, "reduction": "sum"}
    torch.manual_seed(0)
    policy = toy_flow_policy(**config)
    folder = save_policy(tmp_path / kernel, policy, builder="torchrl_tmpo.toys:toy_flow_policy", config=config)
    loaded = load_policy(folder)
    assert type(loaded) is type(policy) and _same_state(policy, loaded)
    samples = [module.sample(batch_size=6, generator=torch.Generator().manual_seed(3))[0]
               for module in (policy, loaded)]
    assert samples[0].shape == (6, 2) and torch.equal(*samples)


def test_toy_flow_policy_uses_a_given_velocity_net_and_names_an_unknown_kernel():
    from torchrl_tmpo.modules import MLPVelocity

    net = MLPVelocity(2, hidden=8)
    assert toy_flow_policy(velocity_net=net).velocity_net is net
    with pytest.raises(ValueError, match="kernel must be one of .*got 'ddim'"):
        toy_flow_policy(kernel="ddim")
    with pytest.raises(ValueError, match="num_steps"):
        toy_flow_policy(num_steps=0)
