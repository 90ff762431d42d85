"""Branch-level schedulers: ranges, ordering, progress, determinism, state, distributions."""

import pytest
import torch

from torchrl_tmpo.collectors import (
    CoarseToFineScheduler,
    RandomWindowScheduler,
    SlidingWindowScheduler,
    truncated_geometric_pmf,
)


@pytest.mark.parametrize("progress", [0.0, 0.3, 0.7, 1.0])
def test_coarse_to_fine_levels_are_distinct_ordered_and_inside_the_bounds(progress):
    scheduler = CoarseToFineScheduler(num_steps=20, num_levels=3, low=0.1, high=0.9, seed=1)
    for _ in range(200):
        levels = scheduler(progress=progress)
        assert levels == sorted(set(levels)) and len(levels) == 3
        assert all(0.1 <= (k + 0.5) / 20 <= 0.9 for k in levels)


def test_coarse_to_fine_mean_moves_later_with_progress():
    scheduler = CoarseToFineScheduler(num_steps=20, num_levels=3, seed=0)
    positions = torch.tensor(scheduler.allowed, dtype=torch.float64)
    means = [float((scheduler.step_probabilities(p) * positions).sum()) for p in torch.linspace(0, 1, 11)]
    assert all(later > earlier for earlier, later in zip(means, means[1:]))
    # and the sampled levels follow: early training branches earlier than late training
    early = torch.tensor([scheduler(progress=0.0) for _ in range(300)], dtype=torch.float64).mean()
    late = torch.tensor([scheduler(progress=1.0) for _ in range(300)], dtype=torch.float64).mean()
    assert late > early + 3


@pytest.mark.parametrize("make", [
    lambda: CoarseToFineScheduler(num_steps=12, num_levels=3, seed=7),
    lambda: RandomWindowScheduler(num_steps=12, num_levels=3, seed=7),
])
def test_determinism_and_state_dict_round_trip(make):
    first, second = make(), make()
    assert [first(progress=0.5) for _ in range(20)] == [second(progress=0.5) for _ in range(20)]
    state = first.state_dict()
    expected = [first(progress=0.2) for _ in range(10)]
    restored = make()
    restored.load_state_dict(state)
    assert [restored(progress=0.2) for _ in range(10)] == expected


def test_random_window_start_follows_the_truncated_geometric_pmf():
    """Chi-square goodness of fit of 20000 window starts."""
    scheduler = RandomWindowScheduler(num_steps=10, num_levels=3, success=0.3, seed=0)
    starts = torch.tensor([scheduler()[0] for _ in range(20000)])
    windows = {tuple(scheduler()) for _ in range(50)}
    assert all(list(w) == list(range(w[0], w[0] + 3)) for w in windows)  # contiguous
    observed = torch.bincount(starts, minlength=8).double()
    expected = truncated_geometric_pmf(0.3, 8) * starts.numel()
    statistic = ((observed - expected) ** 2 / expected).sum()
    p_value = 1 - torch.distributions.Chi2(torch.tensor(7.0, dtype=torch.float64)).cdf(statistic)
    assert p_value > 1e-3, (statistic, p_value)


def test_truncated_geometric_pmf_closed_form():
    pmf = truncated_geometric_pmf(0.25, 4)
    weights = torch.tensor([1, 0.75, 0.75**2, 0.75**3], dtype=torch.float64)
    torch.testing.assert_close(pmf, weights / weights.sum())


def test_sliding_window_shifts_every_tau_iterations():
    scheduler = SlidingWindowScheduler(num_steps=8, num_levels=3, shift=2, every=5)
    starts = [scheduler(iteration=i)[0] for i in range(0, 40, 5)]
    assert starts == [0, 2, 4, 0, 2, 4, 0, 2]  # 6 feasible starts: 0..5


def test_bad_scheduler_arguments_raise():
    with pytest.raises(ValueError, match="num_levels must lie in"):
        CoarseToFineScheduler(num_steps=3, num_levels=4)
    with pytest.raises(ValueError, match="leaves 1 steps of 10; 3 levels are needed"):
        CoarseToFineScheduler(num_steps=10, num_levels=3, low=0.5, high=0.6)
