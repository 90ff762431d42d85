"""Diversity, mode-coverage and fixed-point metrics (pure functions)."""

from torchrl_tmpo.metrics.diversity import (
    diversity_summary,
    feature_cosine_diversity,
    mean_pairwise_distance,
    near_duplicate_rate,
)
from torchrl_tmpo.metrics.fixed_points import (
    marginal_tilt_weights,
    mode_mass_total_variation,
    per_noise_tilt_weights,
    predicted_fixed_point,
    tilted_mode_mass,
)
from torchrl_tmpo.metrics.mode_mass import MODE_KEPT_THRESHOLD, mode_mass, modes_kept, normalized_entropy
from torchrl_tmpo.metrics.route_coverage import label_routes, route_coverage

__all__ = [
    "MODE_KEPT_THRESHOLD",
    "diversity_summary",
    "feature_cosine_diversity",
    "label_routes",
    "marginal_tilt_weights",
    "mean_pairwise_distance",
    "mode_mass",
    "mode_mass_total_variation",
    "modes_kept",
    "near_duplicate_rate",
    "normalized_entropy",
    "per_noise_tilt_weights",
    "predicted_fixed_point",
    "route_coverage",
    "tilted_mode_mass",
]
