"""Stochastic flow/diffusion policies: transition kernels, sampler, velocity networks; TorchRL policies as actors."""

from torchrl_tmpo.modules.action_chunk_policy import CHUNK_POLICY_KERNELS, ActionChunkPolicy, chunk_flow_policy
from torchrl_tmpo.modules.class_conditioning import ClassPromptEmbedding
from torchrl_tmpo.modules.class_mlp_velocity import ClassConditionalMLPVelocity
from torchrl_tmpo.modules.diffusers_velocity import DiffusersVelocity, latent_image_ids, pack_latents, unpack_latents
from torchrl_tmpo.modules.distribution_actor import DistributionActor
from torchrl_tmpo.modules.flow_sampler import FlowSampler, MomentGuard, time_grid
from torchrl_tmpo.modules.lora import (
    DEFAULT_LORA_TARGET_MODULES,
    AdapterDisabledReference,
    adapters_disabled,
    add_lora_adapters,
    lora_parameters,
)
from torchrl_tmpo.modules.mlp_actor import (
    ObservationNormalization,
    episode_kl,
    pre_tanh_normal,
    tanh_normal_mlp_actor,
)
from torchrl_tmpo.modules.outcome_density_flow import OutcomeDensityFlow
from torchrl_tmpo.modules.transition_kernels import (
    DDIM,
    FLOW_TRANSITION_KERNELS,
    EulerODE,
    FlowNoise,
    FlowSDE,
    NoiseHead,
    TransitionKernel,
    flow_transition_kernel,
    gaussian_log_prob,
    vp_alpha_bar,
)
from torchrl_tmpo.modules.velocity_nets import ChunkVelocity, MLPVelocity, sinusoidal_time_embedding

__all__ = [
    "ActionChunkPolicy",
    "AdapterDisabledReference",
    "CHUNK_POLICY_KERNELS",
    "ChunkVelocity",
    "ClassConditionalMLPVelocity",
    "ClassPromptEmbedding",
    "DEFAULT_LORA_TARGET_MODULES",
    "DiffusersVelocity",
    "DistributionActor",
    "DDIM",
    "EulerODE",
    "FlowNoise",
    "FlowSDE",
    "FLOW_TRANSITION_KERNELS",
    "flow_transition_kernel",
    "FlowSampler",
    "MLPVelocity",
    "MomentGuard",
    "NoiseHead",
    "ObservationNormalization",
    "OutcomeDensityFlow",
    "TransitionKernel",
    "adapters_disabled",
    "add_lora_adapters",
    "chunk_flow_policy",
    "episode_kl",
    "gaussian_log_prob",
    "latent_image_ids",
    "lora_parameters",
    "pack_latents",
    "pre_tanh_normal",
    "sinusoidal_time_embedding",
    "tanh_normal_mlp_actor",
    "time_grid",
    "unpack_latents",
    "vp_alpha_bar",
]
