"""Diversity and mode-coverage metrics (pure functions)."""

from torchrl_tmpo.metrics.mode_mass import MODE_KEPT_THRESHOLD, mode_mass, modes_kept, normalized_entropy
from torchrl_tmpo.metrics.route_coverage import label_routes, route_coverage

__all__ = ["MODE_KEPT_THRESHOLD", "label_routes", "mode_mass", "modes_kept", "normalized_entropy", "route_coverage"]
