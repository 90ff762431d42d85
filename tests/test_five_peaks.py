"""Convergence on the one-step five-peak toy: matching keeps modes, reward-max collapses."""

import pytest
import torch

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.collectors import IndependentGroupCollector
from torchrl_tmpo.rewards import FivePeakReward
from torchrl_tmpo.objectives.functional import standardized_target_fixed_point
from torchrl_tmpo.toys import HistogramPolicy

RADIUS = 0.15


def _train(loss_cls, loss_key, steps, seed, **loss_kwargs):
    reward = FivePeakReward.line()
    torch.manual_seed(0)  # the same start for both methods: the uniform histogram
    policy = HistogramPolicy(num_bins=200)
    loss = loss_cls(policy, **loss_kwargs)
    optimizer = torch.optim.Adam(policy.parameters(), lr=0.05)
    generator = torch.Generator().manual_seed(seed)
    for groups in IndependentGroupCollector(policy, lambda x: reward(x), 16, 16, generator=generator,
                                            total_groups=16 * steps):
        out = loss(groups)
        optimizer.zero_grad()
        out[loss_key].backward()
        optimizer.step()
    centers = reward.centers.squeeze(-1).tolist()
    return torch.stack([policy.interval_mass(c - RADIUS, c + RADIUS) for c in centers]), reward


@pytest.mark.parametrize("seed", [0, 1])
def test_trajectory_matching_keeps_all_five_modes_ordered_by_height(seed):
    mass, reward = _train(TrajectoryMatchingLoss, "loss_tm", steps=400, seed=seed, beta=1.0)
    assert (mass >= 0.08).all(), mass
    assert (mass[:-1] > mass[1:]).all(), mass  # heights decrease with the index
    # Independent truth: the population fixed point pi ∝ exp(beta R / sigma_pi) on a fine grid.
    grid = torch.linspace(-1, 1, 20001)[:-1] + 1 / 20000
    weights, _ = standardized_target_fixed_point(reward(grid.unsqueeze(-1)), beta=1.0)
    expected = torch.stack([weights[(grid - c).abs() <= RADIUS].sum() for c in reward.centers.squeeze(-1)])
    torch.testing.assert_close(mass, expected.float(), atol=0.02, rtol=0)


@pytest.mark.parametrize("seed", [0, 1])
def test_reward_maximization_collapses_onto_the_top_mode(seed):
    mass, _ = _train(FlowGRPOLoss, "loss_objective", steps=300, seed=seed, clip_epsilon=0.2)
    assert mass[0] >= 0.8, mass


def test_anchored_target_reaches_the_same_fixed_point_from_a_uniform_reference():
    """pi* ∝ pi_ref exp(beta R~) equals the paper's fixed point when pi_ref is uniform."""
    import copy

    reward = FivePeakReward.line()
    policy = HistogramPolicy(num_bins=200)
    loss = TrajectoryMatchingLoss(policy, beta=1.0, target="anchored", reference_actor=copy.deepcopy(policy))
    optimizer = torch.optim.Adam(policy.parameters(), lr=0.05)
    generator = torch.Generator().manual_seed(0)
    for groups in IndependentGroupCollector(policy, lambda x: reward(x), 16, 16, generator=generator,
                                            total_groups=16 * 400):
        out = loss(groups)
        optimizer.zero_grad()
        out["loss_tm"].backward()
        optimizer.step()
    centers = reward.centers.squeeze(-1)
    mass = torch.stack([policy.interval_mass(c - RADIUS, c + RADIUS) for c in centers.tolist()])
    grid = torch.linspace(-1, 1, 20001)[:-1] + 1 / 20000
    weights, _ = standardized_target_fixed_point(reward(grid.unsqueeze(-1)), beta=1.0)
    expected = torch.stack([weights[(grid - c).abs() <= RADIUS].sum() for c in centers])
    torch.testing.assert_close(mass, expected.float(), atol=0.03, rtol=0)


@pytest.mark.slow
def test_trajectory_matching_stays_multimodal_over_a_long_run():
    """3000 updates (about 15 s): the fixed point is stable, not a slow collapse."""
    mass, _ = _train(TrajectoryMatchingLoss, "loss_tm", steps=3000, seed=0, beta=1.0)
    assert (mass >= 0.08).all(), mass
    assert (mass[:-1] > mass[1:]).all(), mass
