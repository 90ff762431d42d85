"""ChunkVelocity's observation normalization: what it computes, what it saves, what it refuses."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_tmpo.modules import ChunkVelocity


def _net(observation_dim: int = 3) -> ChunkVelocity:
    torch.manual_seed(0)
    return ChunkVelocity(horizon=2, action_dim=2, observation_dim=observation_dim, hidden=16)


def _call(net, observation):
    torch.manual_seed(1)
    x, t = torch.randn(len(observation), 2, 2), torch.rand(len(observation))
    return net(x, t, TensorDict({"observation": observation}, [len(observation)]))


def test_a_normalized_net_sees_the_standardized_observation():
    net, raw = _net(), _net()
    observations = torch.randn(50, 3) * torch.tensor([0.01, 2.0, 5.0]) + torch.tensor([1.3, 0.75, -4.0])
    net.set_observation_normalization(observations)
    torch.testing.assert_close(net.observation_loc, observations.mean(0))
    torch.testing.assert_close(net.observation_scale, observations.std(0))
    standardized = (observations - observations.mean(0)) / observations.std(0)
    # The same weights fed the standardized observation by hand give the same velocity.
    torch.testing.assert_close(_call(net, observations), _call(raw, standardized))


def test_a_constant_feature_is_divided_by_min_scale_and_stays_finite():
    net = _net()
    observations = torch.cat([torch.randn(20, 2), torch.full((20, 1), 0.5)], -1)
    net.set_observation_normalization(observations, min_scale=0.1)
    assert net.observation_scale[2].item() == pytest.approx(0.1)
    assert torch.isfinite(_call(net, observations + 1.0)).all()


def test_the_normalization_travels_in_the_state_dict_and_old_checkpoints_load_as_identity():
    net = _net()
    net.set_observation_normalization(torch.randn(10, 3) * 3 + 2)
    restored = _net()
    restored.load_state_dict(net.state_dict())
    torch.testing.assert_close(restored.observation_loc, net.observation_loc)
    torch.testing.assert_close(restored.observation_scale, net.observation_scale)
    old = {k: v for k, v in net.state_dict().items() if not k.startswith("observation_")}
    legacy = _net()
    legacy.set_observation_normalization(torch.randn(10, 3) * 3 + 2)
    legacy.load_state_dict(old)  # strict: the missing buffers are filled with the identity
    assert torch.equal(legacy.observation_loc, torch.zeros(3)) and torch.equal(legacy.observation_scale, torch.ones(3))


@pytest.mark.parametrize("observations, message", [
    (torch.zeros(5, 4), r"\[N, 3\], got \(5, 4\)"),
    (torch.zeros(5), r"\[N, 3\], got \(5,\)"),
    (torch.zeros(1, 3), "at least 2 observations, got 1"),
])
def test_bad_statistics_input_names_the_shape(observations, message):
    net = _net()
    with pytest.raises(ValueError, match=message):
        net.set_observation_normalization(observations)
    assert torch.equal(net.observation_loc, torch.zeros(3))  # nothing was changed


def test_a_non_positive_min_scale_is_refused():
    with pytest.raises(ValueError, match=r"min_scale must be a finite number > 0, got 0\."):
        _net().set_observation_normalization(torch.randn(4, 3), min_scale=0)
