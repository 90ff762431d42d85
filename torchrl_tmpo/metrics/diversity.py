"""Diversity within a matched prompt group: final-latent distances and feature cosine diversity.

Every function takes the K samples of each of G groups (one prompt per group, the same
prompts for every method compared) and returns one value per group, ``[G]``. The number a
table reports is the mean over the groups (:func:`diversity_summary`); with equal K per group
every group weighs the same.

* :func:`mean_pairwise_distance`: mean L2 distance over the ``K (K - 1) / 2`` pairs of final
  latents of a group (the role of the paper's latent-space diversity measure, LGMD).
* :func:`near_duplicate_rate`: fraction of those pairs closer than a threshold.
* :func:`feature_cosine_diversity`: ``1 - mean pairwise cosine similarity`` of per-sample
  features (the paper's DINOv2 role; here e.g. a classifier's penultimate features).
"""

from __future__ import annotations

import torch

__all__ = ["diversity_summary", "feature_cosine_diversity", "mean_pairwise_distance", "near_duplicate_rate"]


def _check_groups(samples: torch.Tensor, name: str, min_ndim: int = 2) -> None:
    if not isinstance(samples, torch.Tensor):
        raise TypeError(f"{name} must be a tensor [G, K, ...]; got {type(samples).__name__}.")
    if samples.ndim < min_ndim:
        layout = "[G, K, D]" if min_ndim == 3 else "[G, K, ...]"
        raise ValueError(f"{name} must have shape {layout} (G groups of K samples); got shape {tuple(samples.shape)}.")
    if samples.shape[1] < 2:
        raise ValueError(
            f"{name} has shape {tuple(samples.shape)}: a group needs K >= 2 samples along dim 1 to have pairs."
        )
    if not samples.is_floating_point():
        raise TypeError(f"{name} must be floating point; got dtype {samples.dtype}.")
    if not torch.isfinite(samples).all():
        group = int((~torch.isfinite(samples)).flatten(1).any(1).nonzero()[0, 0])
        raise ValueError(f"{name} holds non-finite values (first in group {group}).")


def _pair_mask(k: int, device: torch.device) -> torch.Tensor:
    """The ``i < j`` entries of a ``[K, K]`` matrix: each unordered pair once."""
    return torch.ones(k, k, dtype=torch.bool, device=device).triu(1)


def _pairwise_distances(latents: torch.Tensor) -> torch.Tensor:
    """``[G, K (K - 1) / 2]`` L2 distances of the flattened samples, each pair once."""
    flat = latents.flatten(2)
    # The direct formula, not the matmul expansion: identical samples are at distance exactly 0.
    distances = torch.cdist(flat, flat, compute_mode="donot_use_mm_for_euclid_dist")
    return distances[:, _pair_mask(flat.shape[1], flat.device)]


def mean_pairwise_distance(latents: torch.Tensor) -> torch.Tensor:
    """Mean L2 distance between the samples of each group, over its ``K (K - 1) / 2`` pairs.

    Every sample is flattened (``latents[g, i].flatten()``) and each unordered pair counts
    once. 0 exactly when a group's K samples are identical; invariant to permuting a group
    and to a translation or rotation applied to all samples of a group.

    Args:
        latents: ``[G, K, ...]`` final latents (any trailing shape), floating point, finite.

    Returns:
        ``[G]``: the per-group mean pairwise distance.

    Raises:
        ValueError: if ``latents`` has fewer than 2 dims, ``K < 2``, or non-finite values.
        TypeError: if ``latents`` is not a floating-point tensor.

    Examples:
        >>> latents = torch.tensor([[[0.0, 0.0], [3.0, 4.0]], [[1.0, 1.0], [1.0, 1.0]]])  # G = 2, K = 2
        >>> mean_pairwise_distance(latents)
        tensor([5., 0.])
    """
    _check_groups(latents, "latents")
    return _pairwise_distances(latents).mean(-1)


def near_duplicate_rate(latents: torch.Tensor, threshold: float) -> torch.Tensor:
    """Fraction of each group's sample pairs closer than ``threshold`` (L2, flattened).

    Args:
        latents: ``[G, K, ...]`` final latents, floating point, finite.
        threshold: a pair with distance strictly below it is a near-duplicate (``> 0``).

    Returns:
        ``[G]`` in ``[0, 1]``: near-duplicate pairs over ``K (K - 1) / 2``.

    Raises:
        ValueError: as :func:`mean_pairwise_distance`, or if ``threshold`` is not positive.

    Examples:
        >>> latents = torch.tensor([[[0.0], [0.0], [0.05], [3.0]]])  # three close points, one far
        >>> near_duplicate_rate(latents, threshold=0.1)  # 3 of the 6 pairs
        tensor([0.5000])
    """
    _check_groups(latents, "latents")
    if not threshold > 0:
        raise ValueError(f"threshold must be a positive distance; got {threshold!r}.")
    return (_pairwise_distances(latents) < threshold).to(latents.dtype).mean(-1)


def feature_cosine_diversity(features: torch.Tensor) -> torch.Tensor:
    """``1 - mean pairwise cosine similarity`` of each group's feature vectors.

    0 when a group's features all point the same way, 1 when they are mutually orthogonal
    (or, on average, uncorrelated), 2 for two opposite vectors. Invariant to a positive
    rescaling of any feature vector and to permuting a group. A zero vector has cosine
    similarity 0 with every vector (torch's ``cosine_similarity`` convention, norms clamped
    at ``1e-8``).

    Args:
        features: ``[G, K, D]`` per-sample features, floating point, finite.

    Returns:
        ``[G]``: per-group cosine diversity.

    Raises:
        ValueError: if ``features`` is not ``[G, K, D]`` with ``K >= 2``, or is non-finite.
        TypeError: if ``features`` is not a floating-point tensor.

    Examples:
        >>> orthogonal = torch.eye(3).unsqueeze(0)  # one group of 3 orthogonal features
        >>> same = torch.ones(1, 3, 3)
        >>> [round(value, 6) for value in feature_cosine_diversity(torch.cat([orthogonal, same])).tolist()]
        [1.0, 0.0]
    """
    _check_groups(features, "features", min_ndim=3)
    if features.ndim != 3:
        raise ValueError(f"features must have shape [G, K, D]; got shape {tuple(features.shape)}.")
    unit = features / features.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    similarity = unit @ unit.transpose(1, 2)
    pairs = similarity[:, _pair_mask(features.shape[1], features.device)]
    return 1.0 - pairs.mean(-1)


def diversity_summary(
    latents: torch.Tensor, features: torch.Tensor | None = None, *, duplicate_threshold: float
) -> dict[str, float]:
    """The three diversity numbers of a table row: per-group values averaged over the G groups.

    Args:
        latents: ``[G, K, ...]`` final latents.
        features: ``[G, K, D]`` per-sample features, or None (no ``feature_diversity``).
        duplicate_threshold: see :func:`near_duplicate_rate`.

    Returns:
        ``{"latent_diversity", "near_duplicate_rate"[, "feature_diversity"]}``, each the mean
        over groups of :func:`mean_pairwise_distance`, :func:`near_duplicate_rate` and
        :func:`feature_cosine_diversity`.

    Raises:
        ValueError: as the three functions, or if ``features`` does not have the groups of
            ``latents`` (same G and K).

    Examples:
        >>> latents = torch.tensor([[[0.0, 0.0], [3.0, 4.0]], [[1.0, 1.0], [1.0, 1.0]]])
        >>> diversity_summary(latents, torch.eye(2).expand(2, 2, 2), duplicate_threshold=0.5)
        {'latent_diversity': 2.5, 'near_duplicate_rate': 0.5, 'feature_diversity': 1.0}
    """
    summary = {
        "latent_diversity": mean_pairwise_distance(latents).mean().item(),
        "near_duplicate_rate": near_duplicate_rate(latents, duplicate_threshold).mean().item(),
    }
    if features is not None:
        if features.shape[:2] != latents.shape[:2]:
            raise ValueError(
                f"features of shape {tuple(features.shape)} do not match the groups of latents of shape "
                f"{tuple(latents.shape)}: both need the same [G, K]."
            )
        summary["feature_diversity"] = feature_cosine_diversity(features).mean().item()
    return summary
