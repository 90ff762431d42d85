"""Stochastic flow/diffusion policies (transition kernels, sampler): next release."""

__all__: list[str] = []
