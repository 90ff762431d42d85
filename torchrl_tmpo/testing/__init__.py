"""Small reference policies for tests, doctests and toy examples."""

from torchrl_tmpo.testing.actors import GaussianStepActor, HistogramPolicy, random_groups

__all__ = ["GaussianStepActor", "HistogramPolicy", "random_groups"]
