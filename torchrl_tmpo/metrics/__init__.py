"""Diversity and mode-coverage metrics (pure functions)."""

from torchrl_tmpo.metrics.mode_mass import mode_mass, normalized_entropy
from torchrl_tmpo.metrics.route_coverage import label_routes, route_coverage

__all__ = ["label_routes", "mode_mass", "normalized_entropy", "route_coverage"]
