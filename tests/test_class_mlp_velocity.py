"""ClassConditionalMLPVelocity: image-shaped velocities, conditioned on the class, with clear errors."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_tmpo.modules import FlowSampler, FlowSDE
from torchrl_tmpo.modules.class_mlp_velocity import ClassConditionalMLPVelocity


def test_the_velocity_is_image_shaped_and_depends_on_the_class():
    torch.manual_seed(0)
    net = ClassConditionalMLPVelocity((1, 8, 8), num_classes=10, hidden=16)
    x, t = torch.randn(4, 1, 8, 8), torch.rand(4)
    same = net(x, t, torch.tensor([3, 3, 3, 3]))
    other = net(x, t, torch.tensor([3, 7, 3, 7]))
    assert same.shape == x.shape
    assert torch.equal(same[[0, 2]], other[[0, 2]]) and not torch.allclose(same[[1, 3]], other[[1, 3]])
    # A TensorDict condition and [B, 1] labels give the same velocity as the label tensor.
    assert torch.equal(net(x, t, TensorDict(label=torch.tensor([3, 7, 3, 7]), batch_size=[4])), other)
    assert torch.equal(net(x, t, torch.tensor([[3], [7], [3], [7]])), other)


def test_it_samples_through_the_flow_sampler_and_its_log_prob_is_consistent():
    torch.manual_seed(0)
    sampler = FlowSampler(ClassConditionalMLPVelocity((1, 4, 4), num_classes=3, hidden=16), FlowSDE(0.7),
                          event_shape=(1, 4, 4), num_steps=3)
    images, transitions = sampler.sample(torch.tensor([0, 1, 2]), generator=torch.Generator().manual_seed(0))
    assert images.shape == (3, 1, 4, 4) and transitions.batch_size == (3, 3)
    assert torch.equal(sampler.log_prob(transitions), transitions["log_prob"])  # rescored bit for bit


def test_bad_shapes_and_labels_are_refused_naming_them():
    net = ClassConditionalMLPVelocity((1, 8, 8), num_classes=10, hidden=16)
    x, t = torch.randn(2, 1, 8, 8), torch.rand(2)
    with pytest.raises(ValueError, match=r"x of shape \[B, 1, 8, 8\]"):
        net(torch.randn(2, 64), t, torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="label 10 is outside 0 ... 9"):
        net(x, t, torch.tensor([0, 10]))
    with pytest.raises(ValueError, match=r"integers of shape \[2\]"):
        net(x, t, torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match=r"num_classes must be an integer >= 1, got 0\."):
        ClassConditionalMLPVelocity((1, 8, 8), num_classes=0)
    with pytest.raises(TypeError, match=r"event_shape\[1\] must be an integer, got 8.5 \(float\)\."):
        ClassConditionalMLPVelocity((1, 8.5, 8), num_classes=3)
    with pytest.raises(TypeError, match=r"hidden must be an integer, got True \(bool\)\."):
        ClassConditionalMLPVelocity((1, 8, 8), num_classes=3, hidden=True)
