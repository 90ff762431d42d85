"""Issue 21, first pieces: the KL-budget temperature (REPS's dual on a group's samples) and the
memoryless noise levels, against independent truth (brute-force search, closed forms, the exact
velocity of Gaussian data)."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_tmpo.modules import DDIM, FlowSampler, FlowSDE
from torchrl_tmpo.objectives.functional import kl_budget_temperature


def _kl(beta: torch.Tensor, rewards: torch.Tensor, log_weights: torch.Tensor) -> torch.Tensor:
    """KL(q || r) with r = softmax(log_weights), q ∝ r exp(beta R), straight from the definition."""
    r = torch.softmax(log_weights.double(), -1)
    q = r * torch.exp(beta.unsqueeze(-1) * rewards.double())
    q = q / q.sum(-1, keepdim=True)
    return (q * (q.log() - r.log())).sum(-1)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), budget=st.floats(1e-3, 0.5), scale=st.sampled_from([1e-2, 1.0, 1e2]))
def test_the_solved_temperature_meets_the_budget(seed, budget, scale):
    generator = torch.Generator().manual_seed(seed)
    rewards = scale * torch.rand(3, 8, generator=generator, dtype=torch.float64)
    log_weights = torch.randn(3, 8, generator=generator, dtype=torch.float64)
    supremum = -torch.log_softmax(log_weights, -1).gather(-1, rewards.argmax(-1, keepdim=True)).squeeze(-1)
    beta, kl = kl_budget_temperature(rewards, log_weights, budget)
    reachable = budget < supremum - 1e-3
    torch.testing.assert_close(kl[reachable], torch.full_like(kl[reachable], budget), atol=1e-6, rtol=0)
    # The definition, evaluated naively (it overflows where an unreachable budget caps beta).
    torch.testing.assert_close(_kl(beta, rewards, log_weights)[reachable], kl[reachable], atol=1e-10, rtol=1e-8)


def test_the_temperature_equals_a_brute_force_grid_search():
    generator = torch.Generator().manual_seed(3)
    rewards = torch.rand(4, 6, generator=generator, dtype=torch.float64)
    log_weights = 0.5 * torch.randn(4, 6, generator=generator, dtype=torch.float64)
    grid = torch.logspace(-3, 2, 200_001, dtype=torch.float64)
    for group in range(4):
        kls = _kl(grid, rewards[group].expand(len(grid), -1), log_weights[group].expand(len(grid), -1))
        best = grid[(kls - 0.05).abs().argmin()]
        beta, _ = kl_budget_temperature(rewards[group:group + 1], log_weights[group:group + 1], 0.05)
        assert abs(beta.item() - best.item()) <= 1e-4 * best.item()


def test_scaling_the_rewards_scales_the_temperature_inversely_and_keeps_the_target():
    rewards = torch.tensor([[0.1, 0.7, 0.3, 0.9]], dtype=torch.float64)
    log_weights = torch.tensor([[0.0, -0.5, 0.3, 0.1]], dtype=torch.float64)
    betas = {c: kl_budget_temperature(c * rewards, log_weights, 0.2)[0] for c in (0.01, 1.0, 100.0)}
    for c, beta in betas.items():
        torch.testing.assert_close(beta * c, betas[1.0], rtol=1e-9, atol=0)


def test_two_equally_weighted_samples_match_the_closed_form():
    """K = 2, R = (0, 1), r uniform: KL(beta) = beta sigmoid(beta) - log((1 + e^beta) / 2)."""
    beta, kl = kl_budget_temperature(torch.tensor([[0.0, 1.0]]), torch.zeros(1, 2), 0.1)
    b = beta.item()
    assert b * (1 / (1 + math.exp(-b))) - math.log((1 + math.exp(b)) / 2) == pytest.approx(0.1, abs=1e-9)


def test_an_unreachable_budget_stops_at_the_best_samples_and_equal_rewards_give_zero():
    rewards = torch.tensor([[0.0, 1.0], [2.0, 2.0]])
    beta, kl = kl_budget_temperature(rewards, torch.zeros(2, 2), 5.0)  # the supremum is log 2 for row 0
    assert kl[0].item() == pytest.approx(math.log(2), abs=1e-6) and torch.isfinite(beta).all()
    assert beta[1].item() == 0.0 and kl[1].item() == 0.0


@pytest.mark.parametrize(("arguments", "error", "message"), [
    ({"kl_budget": 0.0}, ValueError, r"kl_budget must be a finite number > 0, got 0.0"),
    ({"kl_budget": float("inf")}, ValueError, r"kl_budget must be a finite number > 0"),
    ({"kl_budget": 0.1, "iterations": 0}, ValueError, r"iterations must be an integer >= 1, got 0"),
])
def test_bad_budgets_are_refused_by_name(arguments, error, message):
    with pytest.raises(error, match=message):
        kl_budget_temperature(torch.zeros(1, 2), torch.zeros(1, 2), **arguments)


def test_mismatched_shapes_are_refused_with_both_shapes():
    with pytest.raises(ValueError, match=r"rewards \(1, 2\) and log_reference_weights \(1, 3\)"):
        kl_budget_temperature(torch.zeros(1, 2), torch.zeros(1, 3), 0.1)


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


@pytest.mark.parametrize(("noise_level", "memoryless"), [(FlowSDE.MEMORYLESS_NOISE_LEVEL, True), (0.3, False)])
def test_the_memoryless_flow_sde_forgets_its_initial_noise(noise_level, memoryless):
    sampler = FlowSampler(_ExactGaussianVelocity(1.5, 0.4), FlowSDE(noise_level), event_shape=(1,), num_steps=200)
    generator = torch.Generator().manual_seed(0)
    initial = torch.randn(20_000, 1, generator=generator)
    with torch.no_grad():
        final, _ = sampler.sample(batch_size=len(initial), noise=initial, generator=generator)
    correlation = torch.corrcoef(torch.stack([initial.squeeze(-1), final.squeeze(-1)]))[0, 1].item()
    assert final.mean().item() == pytest.approx(1.5, abs=0.02) and final.std().item() == pytest.approx(0.4, abs=0.02)
    assert (abs(correlation) < 0.03) if memoryless else (correlation > 0.5)


def test_the_memoryless_constructors():
    assert FlowSDE.memoryless().noise_level == math.sqrt(2)
    assert DDIM().eta == 1.0  # DDPM's posterior variance: the memoryless DDIM level is the default


def _budget_run(reward_scale: float, updates: int = 20):
    """20 Adam updates of a KL-budget matching loss with rewards multiplied by ``reward_scale``."""
    import copy

    from torchrl_tmpo.collectors import IndependentGroupCollector
    from torchrl_tmpo.objectives import TrajectoryMatchingLoss
    from torchrl_tmpo.toys import GaussianStepActor

    torch.manual_seed(0)
    actor = GaussianStepActor(event_dim=2, hidden=16).double()
    loss = TrajectoryMatchingLoss.recommended(actor, copy.deepcopy(actor), kl_budget=0.1)
    optimizer = torch.optim.Adam(actor.parameters(), lr=1e-2)
    collector = IndependentGroupCollector(actor, lambda x: reward_scale * x[..., 0], groups_per_batch=4, group_size=8,
                                          contexts=torch.zeros(4, 2, dtype=torch.float64),
                                          total_groups=4 * updates, generator=torch.Generator().manual_seed(1),
                                          sample_kwargs={"num_steps": 3})
    outputs = []
    for batch in collector:
        out = loss(batch)
        optimizer.zero_grad()
        out["loss_tm"].backward()
        optimizer.step()
        outputs.append(out)
    return torch.cat([p.detach().flatten() for p in actor.parameters()]), outputs


def test_the_kl_budget_loss_trains_the_same_whatever_the_reward_scale():
    parameters = {scale: _budget_run(scale)[0] for scale in (0.01, 1.0, 100.0)}
    for scale in (0.01, 100.0):
        torch.testing.assert_close(parameters[scale], parameters[1.0], atol=1e-5, rtol=0)


def test_the_kl_budget_loss_reports_a_target_at_the_budget():
    _, outputs = _budget_run(1.0, updates=3)
    for out in outputs:
        assert out["target_kl_to_reference"].item() == pytest.approx(0.1, abs=1e-6)
        assert 1.0 <= out["target_effective_sample_size"].item() <= 8.0 and out["beta_solved"].item() > 0


@pytest.mark.parametrize(("arguments", "message"), [
    ({"kl_budget": 0.1, "beta": 1.0, "target": "anchored"}, "give beta or kl_budget, not both"),
    ({"kl_budget": 0.1}, "kl_budget needs target='anchored'"),
    ({"kl_budget": -1.0, "target": "anchored"}, r"kl_budget must be a finite number > 0, got -1.0"),
])
def test_a_kl_budget_loss_is_refused_with_a_reason(arguments, message):
    import copy

    from torchrl_tmpo.objectives import TrajectoryMatchingLoss
    from torchrl_tmpo.toys import GaussianStepActor

    actor = GaussianStepActor(event_dim=2)
    with pytest.raises(ValueError, match=message):
        TrajectoryMatchingLoss(actor, reference_actor=copy.deepcopy(actor), **arguments)


def test_the_kl_budget_loss_gets_micro_batch_from_the_core():
    import copy

    from torchrl_tmpo.collectors import IndependentGroupCollector
    from torchrl_tmpo.objectives import TrajectoryMatchingLoss
    from torchrl_tmpo.toys import GaussianStepActor

    torch.manual_seed(0)
    actor = GaussianStepActor(event_dim=2, hidden=16).double()
    reference = copy.deepcopy(actor)
    with torch.no_grad():
        for parameter in actor.parameters():
            parameter.add_(0.05 * torch.randn_like(parameter))  # off the reference: a non-trivial prior
    batch = next(iter(IndependentGroupCollector(actor, lambda x: x[..., 0], groups_per_batch=3, group_size=6,
                                                contexts=torch.zeros(3, 2, dtype=torch.float64),
                                                generator=torch.Generator().manual_seed(2),
                                                sample_kwargs={"num_steps": 3})))
    gradients = []
    for micro_batch in (None, 4):
        actor.zero_grad()
        TrajectoryMatchingLoss(actor, reference_actor=reference, target="anchored", kl_budget=0.2,
                               micro_batch=micro_batch)(batch)["loss_tm"].backward()
        gradients.append(torch.cat([p.grad.flatten() for p in actor.parameters()]))
    torch.testing.assert_close(gradients[1], gradients[0], rtol=1e-10, atol=1e-12)


def test_one_temperature_for_the_batch_meets_the_budget_on_average_and_equals_a_grid_search():
    generator = torch.Generator().manual_seed(5)
    # Groups with very different reward spreads: one beta must serve them all.
    rewards = torch.rand(3, 6, generator=generator, dtype=torch.float64) * torch.tensor([[0.1], [1.0], [3.0]],
                                                                                       dtype=torch.float64)
    log_weights = 0.3 * torch.randn(3, 6, generator=generator, dtype=torch.float64)
    beta, kl = kl_budget_temperature(rewards, log_weights, 0.05, per_group=False)
    assert torch.equal(beta, beta[:1].expand(3))
    assert kl.mean().item() == pytest.approx(0.05, abs=1e-6)
    torch.testing.assert_close(_kl(beta, rewards, log_weights), kl, atol=1e-10, rtol=1e-8)
    grid = torch.logspace(-3, 2, 200_001, dtype=torch.float64)
    mean_kl = torch.stack([_kl(grid, rewards[g].expand(len(grid), -1), log_weights[g].expand(len(grid), -1))
                           for g in range(3)]).mean(0)
    best = grid[(mean_kl - 0.05).abs().argmin()]
    assert abs(beta[0].item() - best.item()) <= 1e-4 * best.item()
    # The narrow group ends below the budget, the wide one above it.
    assert kl[0] < 0.05 < kl[2]


def test_the_batch_scope_of_the_loss_is_scale_free_and_refuses_unknown_scopes():
    import copy

    from torchrl_tmpo.objectives import TrajectoryMatchingLoss
    from torchrl_tmpo.toys import GaussianStepActor

    actor = GaussianStepActor(event_dim=2)
    loss = TrajectoryMatchingLoss.recommended(actor, copy.deepcopy(actor), kl_budget=0.1, kl_budget_scope="batch")
    assert loss.kl_budget_scope == "batch"
    with pytest.raises(ValueError, match="kl_budget_scope"):
        TrajectoryMatchingLoss.recommended(actor, copy.deepcopy(actor), kl_budget=0.1, kl_budget_scope="context")
    rewards = torch.tensor([[0.1, 0.7, 0.3, 0.9], [0.0, 0.05, 0.02, 0.01]], dtype=torch.float64)
    betas = {c: kl_budget_temperature(c * rewards, torch.zeros_like(rewards), 0.2, per_group=False)[0]
             for c in (0.01, 1.0, 100.0)}
    for c, beta in betas.items():
        torch.testing.assert_close(beta * c, betas[1.0], rtol=1e-9, atol=0)
