"""Toy policies that follow the loss protocol and the collectors' sampling protocol.

* :class:`GaussianStepActor`: chained Gaussian transitions ``x_next ~ N(x + f(x, t), std^2)``,
  with the ``transition_moments`` the reference KL needs.
* :class:`HistogramPolicy`: a one-step 1-D policy with a piecewise-constant density (a
  categorical over bins, uniform inside a bin): exact score, exact mode masses.
* :func:`toy_flow_policy`: the five-mode toy's 2-D flow policy (``examples/five_modes_flow.py``),
  built from plain data (the builder its saved policies name).

They only sample and score; groups come from
:class:`~torchrl_tmpo.collectors.IndependentGroupCollector`.
"""

from torchrl_tmpo.toys.gaussian_step_actor import GaussianStepActor
from torchrl_tmpo.toys.flow_policy import TOY_FLOW_KERNELS, toy_flow_policy
from torchrl_tmpo.toys.histogram_policy import HistogramPolicy

__all__ = ["GaussianStepActor", "HistogramPolicy", "TOY_FLOW_KERNELS", "toy_flow_policy"]
