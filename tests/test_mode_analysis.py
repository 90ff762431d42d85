"""The analysis behind the open question: for fixed-std Gaussian paths the p-term vanishes.

On-policy, a fixed-std Gaussian path's score is ``const - sum_k |eps_k|^2 / 2``: it depends
only on the noise magnitudes, while ``grad s_i = sum_k eps_k / std_k * grad mean_k`` flips
sign with ``eps_k``. So ``E[sum_i p_i grad s_i] = 0`` and the expected matching update is a
policy gradient with advantage ``q_i - 1/K``. For a free-shape density (the histogram
policy) the p-term is not zero: it pulls down what the policy already favours.
"""

import pytest
import torch

from torchrl_tmpo.collectors import IndependentGroupCollector
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity
from torchrl_tmpo.toys import HistogramPolicy

NUM_BATCHES = 1500  # the p-term is heavy-tailed (p is near one-hot): fewer batches overstate z^2


def _p_term_gradient(actor, batch):
    """grad of sum_i sg(p_i) s_i, the p-term of the matching gradient, flattened."""
    transitions = batch["transitions"]
    log_prob = actor.log_prob(transitions).reshape(*batch["trajectories", "episode_reward"].shape, -1)
    scores = log_prob.sum(-1)
    p = torch.softmax(scores.detach(), -1)
    grads = torch.autograd.grad((p * scores).sum(), [q for q in actor.parameters()])
    return torch.cat([g.flatten() for g in grads])


def _mean_squared_z(samples: torch.Tensor) -> float:
    """Mean over coordinates of (mean / standard error)^2: about 1 when the mean is 0."""
    mean = samples.mean(0)
    standard_error = samples.std(0) / samples.shape[0] ** 0.5
    keep = standard_error > 0
    return float(((mean[keep] / standard_error[keep]) ** 2).mean())


@pytest.mark.slow  # ~30 s (make test-slow)
def test_p_term_averages_to_zero_for_fixed_std_flow_sde_paths():
    torch.manual_seed(0)
    sampler = FlowSampler(MLPVelocity(2, hidden=8, time_dim=4), FlowSDE(0.7), event_shape=(2,), num_steps=4,
                          reduction="mean")
    generator = torch.Generator().manual_seed(1)
    collector = IndependentGroupCollector(sampler, lambda x: x[..., 0], groups_per_batch=4, group_size=8,
                                          generator=generator, total_groups=4 * NUM_BATCHES)
    samples = torch.stack([_p_term_gradient(sampler, batch) for batch in collector])
    # Under a zero mean each z^2 is ~chi^2(1); their average over the 146 correlated
    # coordinates measured 0.5-1.3 across seeds at this size; a real bias grows linearly in N.
    assert _mean_squared_z(samples) < 2.5


def test_p_term_does_not_vanish_for_a_free_shape_density():
    torch.manual_seed(0)
    policy = HistogramPolicy(num_bins=20)
    with torch.no_grad():
        policy.logits.copy_(torch.randn(20))
    generator = torch.Generator().manual_seed(1)
    collector = IndependentGroupCollector(policy, lambda x: x[..., 0], 4, 8, generator=generator, total_groups=4 * 200)
    samples = torch.stack([_p_term_gradient(policy, batch) for batch in collector])
    assert _mean_squared_z(samples) > 50.0  # measured > 2000
