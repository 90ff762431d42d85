"""Group diversity metrics against closed forms, brute-force loops and invariances."""

import itertools
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_tmpo.metrics import (
    diversity_summary,
    feature_cosine_diversity,
    mean_pairwise_distance,
    near_duplicate_rate,
)

HYPOTHESIS = settings(max_examples=40, deadline=None)


def brute_force(samples: torch.Tensor, pair_value) -> torch.Tensor:
    """Mean of ``pair_value(a, b)`` over every i < j pair of each group, by plain loops."""
    per_group = []
    for group in samples.double():
        values = [pair_value(group[i].flatten(), group[j].flatten())
                  for i, j in itertools.combinations(range(len(group)), 2)]
        per_group.append(sum(values) / len(values))
    return torch.tensor(per_group, dtype=torch.float64)


def euclidean(a, b):
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a.tolist(), b.tolist())))


def cosine(a, b):
    a, b = a.tolist(), b.tolist()
    return sum(x * y for x, y in zip(a, b)) / math.sqrt(sum(x * x for x in a) * sum(y * y for y in b))


def random_groups(shape, seed=0):
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


# ----------------------------------------------------------------- closed forms

def test_two_points_distance_is_their_distance():
    a, b = torch.tensor([1.0, -2.0, 0.5]), torch.tensor([-1.0, 2.0, 2.5])
    expected = (a - b).norm()
    assert mean_pairwise_distance(torch.stack([a, b])[None]).item() == pytest.approx(expected.item())


def test_identical_samples_have_zero_distance_and_are_all_duplicates():
    latents = torch.randn(1, 1, 4, 8, 8).expand(3, 6, 4, 8, 8).contiguous()
    assert torch.equal(mean_pairwise_distance(latents), torch.zeros(3))
    assert torch.equal(near_duplicate_rate(latents, threshold=1e-6), torch.ones(3))


def test_identical_samples_are_the_minimum_and_independent_noise_is_higher():
    noise = random_groups((4, 8, 1, 8, 8))
    identical = noise[:, :1].expand_as(noise)
    assert (mean_pairwise_distance(identical) == 0).all()
    assert (mean_pairwise_distance(noise) > 0).all()
    # Independent standard normals in D dims sit about sqrt(2 D) apart.
    assert mean_pairwise_distance(noise).mean().item() == pytest.approx(math.sqrt(2 * 64), rel=0.1)


def test_duplicates_are_counted_exactly():
    # Group 0: points at 0, 0, 10 and 20 on a line: one pair (0, 0) of six is closer than 1.
    # Group 1: 0, 0.5, 0.9, 5: pairs below 1 are (0, 0.5), (0, 0.9), (0.5, 0.9): three of six.
    latents = torch.tensor([[[0.0], [0.0], [10.0], [20.0]], [[0.0], [0.5], [0.9], [5.0]]])
    torch.testing.assert_close(near_duplicate_rate(latents, threshold=1.0), torch.tensor([1 / 6, 3 / 6]))
    # Strictly below: a pair exactly at the threshold is not a duplicate.
    assert near_duplicate_rate(torch.tensor([[[0.0], [1.0]]]), threshold=1.0).item() == 0.0


def test_orthogonal_features_have_diversity_one():
    for k in (2, 3, 5):
        rotation, _ = torch.linalg.qr(random_groups((k, k), seed=k))
        scales = torch.arange(1, k + 1, dtype=torch.float64)[:, None]
        features = (rotation.T * scales)[None]  # mutually orthogonal rows of different lengths
        assert feature_cosine_diversity(features).item() == pytest.approx(1.0, abs=1e-12)


def test_identical_features_have_diversity_zero_and_opposite_two():
    direction = random_groups((1, 1, 7))
    assert feature_cosine_diversity(direction.expand(1, 4, 7)).item() == pytest.approx(0.0, abs=1e-12)
    assert feature_cosine_diversity(torch.cat([direction, -direction], 1)).item() == pytest.approx(2.0)


# ----------------------------------------------------------------- brute force

def test_distance_matches_brute_force():
    latents = random_groups((3, 5, 2, 3, 3))
    torch.testing.assert_close(mean_pairwise_distance(latents), brute_force(latents, euclidean))


def test_duplicate_rate_matches_brute_force():
    latents = random_groups((4, 6, 3))
    threshold = 1.5
    expected = brute_force(latents, lambda a, b: float(euclidean(a, b) < threshold))
    torch.testing.assert_close(near_duplicate_rate(latents, threshold), expected)


def test_cosine_diversity_matches_brute_force():
    features = random_groups((3, 6, 10))
    expected = 1.0 - brute_force(features, cosine)
    torch.testing.assert_close(feature_cosine_diversity(features), expected)


def test_summary_is_the_mean_over_groups():
    latents, features = random_groups((5, 4, 6), seed=1), random_groups((5, 4, 3), seed=2)
    summary = diversity_summary(latents, features, duplicate_threshold=2.0)
    assert summary["latent_diversity"] == pytest.approx(brute_force(latents, euclidean).mean().item())
    duplicates = brute_force(latents, lambda a, b: float(euclidean(a, b) < 2.0))
    assert summary["near_duplicate_rate"] == pytest.approx(duplicates.mean().item())
    assert summary["feature_diversity"] == pytest.approx(1.0 - brute_force(features, cosine).mean().item())
    assert set(diversity_summary(latents, duplicate_threshold=2.0)) == {"latent_diversity", "near_duplicate_rate"}


# ----------------------------------------------------------------- invariances

groups_strategy = st.tuples(st.integers(1, 3), st.integers(2, 6), st.integers(1, 5), st.integers(0, 2**16))


@HYPOTHESIS
@given(groups_strategy, st.randoms(use_true_random=False))
def test_permutation_within_a_group_changes_nothing(spec, rng):
    g, k, d, seed = spec
    samples = random_groups((g, k, d), seed)
    permuted = torch.stack([group[torch.tensor(rng.sample(range(k), k))] for group in samples])
    torch.testing.assert_close(mean_pairwise_distance(permuted), mean_pairwise_distance(samples))
    torch.testing.assert_close(near_duplicate_rate(permuted, 1.0), near_duplicate_rate(samples, 1.0))
    torch.testing.assert_close(feature_cosine_diversity(permuted), feature_cosine_diversity(samples))


@HYPOTHESIS
@given(groups_strategy)
def test_distances_are_invariant_to_translation_and_rotation(spec):
    g, k, d, seed = spec
    samples = random_groups((g, k, d), seed)
    rotation, _ = torch.linalg.qr(random_groups((g, d, d), seed + 1))  # one orthogonal map per group
    shift = 10 * random_groups((g, 1, d), seed + 2)
    moved = samples @ rotation + shift
    torch.testing.assert_close(mean_pairwise_distance(moved), mean_pairwise_distance(samples))
    # Duplicates are counted away from the threshold, where rounding cannot flip a pair.
    threshold = mean_pairwise_distance(samples).median().item()
    moved_rate, rate = near_duplicate_rate(moved, threshold), near_duplicate_rate(samples, threshold)
    distances = torch.cdist(samples, samples)
    if ((distances - threshold).abs() > 1e-6).all():
        torch.testing.assert_close(moved_rate, rate)


@HYPOTHESIS
@given(groups_strategy, st.floats(0.01, 100.0))
def test_cosine_diversity_is_invariant_to_positive_scaling(spec, largest_scale):
    g, k, d, seed = spec
    features = random_groups((g, k, d), seed)
    scales = 0.01 + largest_scale * torch.rand(g, k, 1, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    torch.testing.assert_close(feature_cosine_diversity(features * scales), feature_cosine_diversity(features))


# ----------------------------------------------------------------- bad input

@pytest.mark.parametrize("fn", [mean_pairwise_distance, lambda x: near_duplicate_rate(x, 1.0), feature_cosine_diversity])
def test_a_group_of_one_is_refused(fn):
    with pytest.raises(ValueError, match=r"K >= 2.*\(3, 1, 4\)|\(3, 1, 4\).*K >= 2"):
        fn(torch.zeros(3, 1, 4))


def test_non_finite_latents_name_the_group():
    latents = torch.zeros(3, 2, 4)
    latents[2, 1, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite.*group 2"):
        mean_pairwise_distance(latents)


def test_features_must_be_three_dimensional_and_float():
    with pytest.raises(ValueError, match=r"\[G, K, D\].*\(2, 3, 4, 5\)"):
        feature_cosine_diversity(torch.zeros(2, 3, 4, 5))
    with pytest.raises(TypeError, match="floating point.*int64"):
        feature_cosine_diversity(torch.zeros(2, 3, 4, dtype=torch.long))


def test_threshold_must_be_positive():
    with pytest.raises(ValueError, match="threshold.*-1"):
        near_duplicate_rate(torch.zeros(1, 2, 3), threshold=-1)


def test_summary_refuses_features_of_other_groups():
    with pytest.raises(ValueError, match=r"\(2, 3, 5\).*\(2, 4, 6\)"):
        diversity_summary(torch.zeros(2, 4, 6), torch.ones(2, 3, 5), duplicate_threshold=1.0)
