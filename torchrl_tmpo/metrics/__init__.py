"""Diversity and mode-coverage metrics (pure functions)."""

from torchrl_tmpo.metrics.diversity import (
    diversity_summary,
    feature_cosine_diversity,
    mean_pairwise_distance,
    near_duplicate_rate,
)
from torchrl_tmpo.metrics.mode_mass import MODE_KEPT_THRESHOLD, mode_mass, modes_kept, normalized_entropy
from torchrl_tmpo.metrics.route_coverage import label_routes, route_coverage

__all__ = [
    "MODE_KEPT_THRESHOLD",
    "diversity_summary",
    "feature_cosine_diversity",
    "label_routes",
    "mean_pairwise_distance",
    "mode_mass",
    "modes_kept",
    "near_duplicate_rate",
    "normalized_entropy",
    "route_coverage",
]
