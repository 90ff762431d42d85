"""Diversity and mode-coverage metrics (pure functions)."""

from torchrl_tmpo.metrics.mode_mass import mode_mass, normalized_entropy

__all__ = ["mode_mass", "normalized_entropy"]
