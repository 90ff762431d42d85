"""Test helpers. The toy policies live in :mod:`torchrl_tmpo.toys` and are re-exported here for
compatibility; :func:`random_groups` is deprecated (use
:class:`~torchrl_tmpo.collectors.IndependentGroupCollector`)."""

from torchrl_tmpo.testing.actors import GaussianStepActor, HistogramPolicy, random_groups

__all__ = ["GaussianStepActor", "HistogramPolicy", "random_groups"]
