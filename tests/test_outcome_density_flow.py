"""OutcomeDensityFlow: exact outcome log-density of an Euler flow, against closed forms."""

import pytest
import torch
from torch import nn

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors import IndependentGroupCollector
from torchrl_tmpo.modules import MLPVelocity, OutcomeDensityFlow


class LinearVelocity(nn.Module):
    """v(x, t) = x A^T: the Euler map is linear, its density Gaussian in closed form."""

    def __init__(self, matrix):
        super().__init__()
        self.matrix = nn.Parameter(matrix)

    def forward(self, x, t, cond=None):
        return x @ self.matrix.T


def test_log_density_equals_the_closed_form_of_a_linear_flow():
    matrix = torch.tensor([[0.5, -0.3], [0.2, -0.4]], dtype=torch.float64)
    policy = OutcomeDensityFlow(LinearVelocity(matrix), event_dim=2, num_steps=6).double()
    # z = M x with M = prod_k (I + h_k A) (the encoder's steps, all h = 1/6 here)
    step = torch.eye(2, dtype=torch.float64) + matrix / 6
    encoder = torch.linalg.matrix_power(step, 6)
    covariance = torch.linalg.inv(encoder.T @ encoder)
    expected = torch.distributions.MultivariateNormal(torch.zeros(2, dtype=torch.float64), covariance)
    x = torch.randn(50, 2, dtype=torch.float64)
    torch.testing.assert_close(policy.outcome_log_prob(x), expected.log_prob(x))


def test_density_integrates_to_one_and_sampling_inverts_the_map():
    torch.manual_seed(0)
    policy = OutcomeDensityFlow(MLPVelocity(2, hidden=16), event_dim=2, num_steps=16, tolerance=1e-5)
    grid = torch.linspace(-6, 6, 241)
    points = torch.stack(torch.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
    with torch.no_grad():
        mass = policy.outcome_log_prob(points).exp().sum() * (12 / 240) ** 2
    assert abs(mass.item() - 1.0) < 0.01
    z = torch.randn(64, 2, generator=torch.Generator().manual_seed(1))
    x, residual = policy.decode(z)
    assert residual <= 1e-5
    with torch.no_grad():
        torch.testing.assert_close(policy.encode(x)[0], z, atol=1e-4, rtol=0)


def test_recorded_log_prob_is_recomputed_exactly_and_gradients_flow():
    torch.manual_seed(0)
    policy = OutcomeDensityFlow(MLPVelocity(2, hidden=16), event_dim=2, num_steps=8)
    td = next(iter(IndependentGroupCollector(policy, lambda x: x[..., 0], groups_per_batch=3, group_size=4,
                                             generator=torch.Generator().manual_seed(2))))
    assert td["transitions"].batch_size == (3, 4)
    assert torch.equal(policy.log_prob(td["transitions"]), td["transitions", "log_prob"])
    TrajectoryMatchingLoss(policy)(td)["loss_tm"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.velocity_net.parameters())


def test_failed_inversion_raises():
    # I + h A is singular for A = -2 I, h = 1/2: the encoder step is not invertible.
    policy = OutcomeDensityFlow(LinearVelocity(-2.0 * torch.eye(2)), event_dim=2, num_steps=2)
    with pytest.raises(RuntimeError, match="could not invert its Euler map"):
        policy.sample(batch_size=4)


def test_an_unknown_reduction_is_refused():
    policy = OutcomeDensityFlow(MLPVelocity(2, hidden=8), event_dim=2, num_steps=2)
    _, transitions = policy.sample(batch_size=2)
    with pytest.raises(ValueError, match=r"reduction must be one of \('sum', 'mean'\), got 'max'\."):
        policy.log_prob(transitions, reduction="max")
