"""The predicted fixed points: marginal tilt vs per-noise tilt (torchrl_tmpo/metrics/fixed_points.py).

Truth is computed independently: ``torch.softmax`` by hand, the cases where no tilt can act
(one completion per noise; the noise alone decides the reward), and the exact velocity field of
Gaussian data driven through ``FlowSDE`` at the memoryless level and at ``a = 0.3``.
"""

import math

import pytest
import torch

from torchrl_tmpo.metrics import (
    marginal_tilt_weights,
    mode_mass_total_variation,
    per_noise_tilt_weights,
    predicted_fixed_point,
    tilted_mode_mass,
)
from torchrl_tmpo.modules import FlowSampler, FlowSDE


def test_the_marginal_weights_are_one_softmax_over_all_samples():
    rewards = torch.tensor([[0.3, -1.0, 2.0], [0.5, 0.5, 0.0]])
    expected = torch.softmax(1.7 * rewards.double().flatten(), dim=0).reshape(2, 3)
    torch.testing.assert_close(marginal_tilt_weights(rewards, 1.7), expected)
    torch.testing.assert_close(marginal_tilt_weights(rewards.flatten(), 1.7), expected.flatten())


def test_the_per_noise_weights_are_a_softmax_per_row_divided_by_the_rows():
    rewards = torch.tensor([[0.3, -1.0, 2.0], [0.5, 0.5, 0.0]])
    weights = per_noise_tilt_weights(rewards, 1.7)
    for row in range(2):
        torch.testing.assert_close(weights[row], torch.softmax(1.7 * rewards[row].double(), dim=0) / 2)
    assert weights.dtype == torch.float64 and weights.sum().item() == pytest.approx(1.0)


def test_with_one_completion_per_noise_no_tilt_can_act():
    rewards = torch.randn(7, 1, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(per_noise_tilt_weights(rewards, 50.0), torch.full((7, 1), 1 / 7, dtype=torch.float64))


def test_at_a_huge_beta_one_completion_per_noise_counts():
    rewards = torch.tensor([[0.0, 1.0, 0.5], [2.0, -5.0, 0.0]])
    point = predicted_fixed_point(rewards, torch.zeros(2, 3, dtype=torch.long), 1e6, 1, per_noise=True)
    assert point["effective_completions_per_noise"].item() == pytest.approx(1.0)
    assert point["effective_sample_size"].item() == pytest.approx(2.0)


def test_the_weights_stay_finite_at_a_huge_beta():
    rewards = torch.tensor([[0.0, 1.0, 1.0 - 1e-3], [2.0, -5.0, 0.0]])
    for weights in (marginal_tilt_weights(rewards, 1e6), per_noise_tilt_weights(rewards, 1e6)):
        assert torch.isfinite(weights).all() and weights.sum().item() == pytest.approx(1.0)
    torch.testing.assert_close(per_noise_tilt_weights(rewards, 1e6),
                               torch.tensor([[0.0, 0.5, 0.0], [0.5, 0.0, 0.0]], dtype=torch.float64))
    assert marginal_tilt_weights(rewards, 1e6)[1, 0].item() == 1.0


def test_the_mode_mass_sums_the_weights_of_each_mode():
    weights = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64)
    modes = torch.tensor([2, -1, 0, 2])
    torch.testing.assert_close(tilted_mode_mass(weights, modes, 3),
                               torch.tensor([0.3, 0.0, 0.5], dtype=torch.float64))


def test_rewards_independent_of_the_noise_give_the_same_two_predictions():
    generator = torch.Generator().manual_seed(0)
    modes = torch.randint(0, 3, (400, 400), generator=generator)
    rewards = torch.tensor([0.0, 0.5, 1.0])[modes] + 0.1 * torch.randn(400, 400, generator=generator)
    per_noise = predicted_fixed_point(rewards, modes, 3.0, 3, per_noise=True)
    marginal = predicted_fixed_point(rewards, modes, 3.0, 3, per_noise=False)
    torch.testing.assert_close(per_noise["mode_mass"], marginal["mode_mass"], atol=5e-3, rtol=0)
    assert per_noise["reward"].item() == pytest.approx(marginal["reward"].item(), abs=5e-3)
    # and both are the exact tilt of the uniform label distribution
    exact = torch.softmax(3.0 * torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64), dim=0)
    torch.testing.assert_close(marginal["mode_mass"], exact, atol=1e-2, rtol=0)


def test_when_the_noise_decides_the_reward_the_per_noise_tilt_is_the_reference():
    generator = torch.Generator().manual_seed(1)
    modes = torch.randint(0, 2, (300, 1), generator=generator).expand(300, 8)  # M identical completions
    rewards = modes.double()
    per_noise = predicted_fixed_point(rewards, modes, 4.0, 2, per_noise=True)
    marginal = predicted_fixed_point(rewards, modes, 4.0, 2, per_noise=False)
    reference = torch.stack([(modes == k).double().mean() for k in range(2)])
    torch.testing.assert_close(per_noise["mode_mass"], reference)
    assert per_noise["kl_to_reference"].item() == pytest.approx(0.0, abs=1e-12)
    assert per_noise["effective_sample_size"].item() == pytest.approx(300 * 8)
    assert per_noise["effective_completions_per_noise"].item() == pytest.approx(8)  # ties: all 8 count
    share = reference[1] * math.exp(4.0) / (reference[1] * math.exp(4.0) + reference[0])
    assert marginal["mode_mass"][1].item() == pytest.approx(share.item())
    assert marginal["kl_to_reference"].item() > 0.5


def test_total_variation_counts_the_mass_outside_every_mode():
    assert mode_mass_total_variation([0.5, 0.5], [0.5, 0.5]) == 0.0
    assert mode_mass_total_variation([0.5, 0.5], [1.0, 0.0]) == pytest.approx(0.5)
    assert mode_mass_total_variation(torch.tensor([0.4, 0.4]), [0.5, 0.5]) == pytest.approx(0.2)
    assert mode_mass_total_variation([1.0, 0.0], [0.0, 0.0]) == pytest.approx(1.0)


@pytest.mark.parametrize(("call", "error", "message"), [
    (lambda: per_noise_tilt_weights(torch.zeros(6), 1.0), ValueError, r"\[N, M\].*got shape \(6,\)"),
    (lambda: marginal_tilt_weights(torch.zeros(0), 1.0), ValueError, r"at least one sample, got shape \(0,\)"),
    (lambda: marginal_tilt_weights(torch.tensor([0.0, float("nan")]), 1.0), ValueError, r"finite.*\(2,\)"),
    (lambda: marginal_tilt_weights(torch.zeros(3), -1.0), ValueError, "beta must be a finite number >= 0"),
    (lambda: tilted_mode_mass(torch.ones(2, 3), torch.zeros(3, 2, dtype=torch.long), 2), ValueError,
     r"weights \(2, 3\) and modes \(3, 2\)"),
    (lambda: tilted_mode_mass(torch.ones(2), torch.tensor([0, 5]), 2), ValueError, r"\[-1, 2\).*\[0, 5\]"),
    (lambda: tilted_mode_mass(torch.ones(2), torch.zeros(2), 2), TypeError, "integer labels"),
    (lambda: predicted_fixed_point(torch.zeros(2, 3), torch.zeros(2, 4, dtype=torch.long), 1.0, 2, per_noise=False),
     ValueError, r"rewards \(2, 3\) and modes \(2, 4\)"),
    (lambda: mode_mass_total_variation([0.5, 0.5], [1.0]), ValueError, r"shapes \(2,\) and \(1,\)"),
])
def test_bad_input_is_refused_naming_the_shapes(call, error, message):
    with pytest.raises(error, match=message):
        call()


class _ExactGaussianVelocity(torch.nn.Module):
    """The exact flow velocity ``E[noise - x0 | x_t]`` of data ``N(mean, std^2)``, ``x_t = (1 - t) x0 + t noise``."""

    def __init__(self, mean: float, std: float) -> None:
        super().__init__()
        self.mean, self.std = mean, std

    def forward(self, x, t, cond=None):
        t = torch.as_tensor(t, dtype=x.dtype).reshape(-1, *([1] * (x.dim() - 1))) if torch.is_tensor(t) else t
        centred = x - (1 - t) * self.mean
        variance = (1 - t) ** 2 * self.std**2 + t**2
        return t / variance * centred - (self.mean + (1 - t) * self.std**2 / variance * centred)


def _two_mode_predictions(noise_level: float) -> tuple[float, float]:
    """Mode-1 mass of both predictions for reward ``1[x >= mean]`` at beta 2, from 200 noises x 50 completions."""
    num_noises, completions = 200, 50
    sampler = FlowSampler(_ExactGaussianVelocity(1.5, 0.4), FlowSDE(noise_level), event_shape=(1,), num_steps=100)
    generator = torch.Generator().manual_seed(0)
    noise = torch.randn(num_noises, 1, generator=generator).repeat_interleave(completions, dim=0)
    with torch.no_grad():
        final, _ = sampler.sample(batch_size=len(noise), noise=noise, generator=generator)
    modes = (final[:, 0] >= 1.5).long().reshape(num_noises, completions)
    assert modes.double().mean().item() == pytest.approx(0.5, abs=0.03)  # the reference: half in each mode
    per_noise, marginal = (predicted_fixed_point(modes.double(), modes, 2.0, 2, per_noise=flag)["mode_mass"][1].item()
                           for flag in (True, False))
    return per_noise, marginal


def test_at_the_memoryless_level_the_per_noise_tilt_is_the_marginal_tilt():
    per_noise, marginal = _two_mode_predictions(FlowSDE.MEMORYLESS_NOISE_LEVEL)
    # measured: per-noise 0.878, marginal 0.882 (seeds 0, 1: differences 0.003; the finite-M
    # self-normalization bias of the per-noise estimate is about 0.003)
    assert marginal == pytest.approx(math.exp(2) / (1 + math.exp(2)), abs=0.02)
    assert abs(marginal - per_noise) < 0.02


def test_below_the_memoryless_level_the_per_noise_tilt_falls_short_of_the_marginal_tilt():
    per_noise, marginal = _two_mode_predictions(0.3)
    # measured: per-noise 0.791, marginal 0.878 (difference 0.087 on seed 0, 0.101 on seed 1)
    assert marginal == pytest.approx(math.exp(2) / (1 + math.exp(2)), abs=0.02)
    assert marginal - per_noise > 0.05
