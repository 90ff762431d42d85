"""The text-to-image digits task's policy, rebuilt from plain data (what ``examples/t2i_digits.py`` trains).

The "prompt" is a digit (0-9) and the image an ``8 x 8`` grey-scale digit
(:data:`~torchrl_tmpo.rewards.DIGIT_IMAGE_SHAPE`). The policy is a
:class:`~torchrl_tmpo.modules.FlowSampler` with a Flow-SDE kernel around a class-conditional
velocity network: a tiny diffusers Flux or SD3 transformer
(:class:`~torchrl_tmpo.modules.DiffusersVelocity` + :class:`~torchrl_tmpo.modules.ClassPromptEmbedding`),
optionally with peft LoRA adapters, or a small MLP
(:class:`~torchrl_tmpo.modules.ClassConditionalMLPVelocity`).

:func:`digit_flow_policy` builds it from plain JSON data (the model's name, the number of
denoising steps, the noise level, the LoRA rank), which is what makes a trained policy loadable
with :func:`~torchrl_tmpo.trainers.load_policy`: the example saves each trained policy with
``builder=DIGIT_POLICY_BUILDER`` and those arguments as its ``config``, so that::

    policy = load_policy("runs/t2i_digits/policies/tmpo_recommended_seed0")
    images, _ = policy.sample(torch.arange(10))

:func:`save_lora_adapter` also writes the adapters of a LoRA policy in peft's own format
(``adapter_config.json`` + ``adapter_model.safetensors``), for tools that read peft adapters.

The module sits in :mod:`torchrl_tmpo.experiments`, beside the examples' harness, rather than in
:mod:`torchrl_tmpo.tasks`: it builds policy modules, which the tasks do not import.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from safetensors.torch import save
from tensordict import TensorDictBase
from torch import nn

from torchrl_tmpo.checks import atomic_file, check_choice, check_integer, check_number
from torchrl_tmpo.experiments.device import seeded_generator
from torchrl_tmpo.metrics.diversity import diversity_summary
from torchrl_tmpo.modules.class_conditioning import ClassPromptEmbedding
from torchrl_tmpo.modules.class_mlp_velocity import ClassConditionalMLPVelocity
from torchrl_tmpo.modules.diffusers_velocity import DiffusersVelocity
from torchrl_tmpo.modules.flow_sampler import FlowSampler
from torchrl_tmpo.modules.lora import add_lora_adapters
from torchrl_tmpo.modules.transition_kernels import FlowSDE
from torchrl_tmpo.rewards import DIGIT_IMAGE_SHAPE, DIGIT_NUM_CLASSES

__all__ = ["DIGIT_DUPLICATE_THRESHOLD", "DIGIT_POLICY_BUILDER", "DIGIT_VELOCITY_MODELS", "digit_diversity",
           "digit_flow_policy", "digit_velocity", "sample_digit_evaluation", "save_lora_adapter"]

DIGIT_VELOCITY_MODELS = ("flux-tiny", "sd3-tiny", "mlp")
"""The velocity networks :func:`digit_velocity` builds (``"mlp"`` needs no diffusers)."""
DIGIT_POLICY_BUILDER = "torchrl_tmpo.experiments.t2i_digits:digit_flow_policy"
"""The ``builder`` to give :func:`~torchrl_tmpo.trainers.save_policy` for a :func:`digit_flow_policy`."""
DIGIT_DUPLICATE_THRESHOLD = 2.0
"""Two digit images closer than this (L2 over the 64 pixels in ``[-1, 1]``) are near-duplicates: about half
the mean distance between two real digits of the same class (3.9)."""
EVALUATION_SEED_OFFSET = 10_000
"""The evaluation noise of seed ``s`` is drawn from seed ``EVALUATION_SEED_OFFSET + s``: apart from training's."""
ADAPTER_CONFIG_FILE = "adapter_config.json"
ADAPTER_WEIGHTS_FILE = "adapter_model.safetensors"


def digit_velocity(model: str = "flux-tiny") -> nn.Module:
    """A fresh class-conditional velocity network for the 8x8 digits, initialized from torch's global RNG.

    * ``"flux-tiny"``: a ``diffusers.FluxTransformer2DModel`` (one double and two single
      blocks, ~0.3 M parameters); the ``1 x 8 x 8`` latent is packed into 16 tokens of 4
      channels, as ``FluxPipeline`` packs;
    * ``"sd3-tiny"``: a ``diffusers.SD3Transformer2DModel`` (three blocks) that patchifies 2x2
      itself (16 tokens);
    * ``"mlp"``: a :class:`~torchrl_tmpo.modules.ClassConditionalMLPVelocity` (hidden width 256).

    The transformers are wrapped in :class:`~torchrl_tmpo.modules.DiffusersVelocity` with a
    learned :class:`~torchrl_tmpo.modules.ClassPromptEmbedding` of the ten digits.

    Args:
        model: one of :data:`DIGIT_VELOCITY_MODELS`.

    Returns:
        The velocity module (``velocity(x, t, cond)``).

    Raises:
        ValueError: ``model`` is not one of :data:`DIGIT_VELOCITY_MODELS`.
        ImportError: a transformer was asked for and diffusers is not installed.

    Examples:
        >>> import torch
        >>> _ = torch.manual_seed(0)
        >>> velocity = digit_velocity("mlp")
        >>> velocity(torch.zeros(2, 1, 8, 8), torch.ones(2), torch.tensor([3, 7])).shape
        torch.Size([2, 1, 8, 8])
        >>> digit_velocity("flux")
        Traceback (most recent call last):
        ...
        ValueError: model must be one of ['flux-tiny', 'sd3-tiny', 'mlp'], got 'flux'.
    """
    if model not in DIGIT_VELOCITY_MODELS:
        raise ValueError(f"model must be one of {list(DIGIT_VELOCITY_MODELS)}, got {model!r}.")
    if model == "mlp":
        return ClassConditionalMLPVelocity(DIGIT_IMAGE_SHAPE, DIGIT_NUM_CLASSES, hidden=256)
    import diffusers

    if model == "flux-tiny":  # 8x8x1 latents packed into 16 tokens of 4 channels, as FluxPipeline packs
        transformer = diffusers.FluxTransformer2DModel(
            patch_size=1, in_channels=4, num_layers=1, num_single_layers=2, attention_head_dim=16,
            num_attention_heads=4, joint_attention_dim=32, pooled_projection_dim=32, axes_dims_rope=(4, 6, 6))
    else:  # SD3 patchifies 2x2 itself: 16 tokens
        transformer = diffusers.SD3Transformer2DModel(
            sample_size=8, patch_size=2, in_channels=1, num_layers=3, attention_head_dim=16, num_attention_heads=4,
            joint_attention_dim=32, caption_projection_dim=64, pooled_projection_dim=32, out_channels=1,
            pos_embed_max_size=4)
    return DiffusersVelocity(transformer,
                             cond_encoder=ClassPromptEmbedding.for_transformer(transformer, DIGIT_NUM_CLASSES))


def digit_flow_policy(
    model: str = "flux-tiny",
    *,
    num_steps: int = 10,
    noise_level: float = 0.7,
    lora_rank: int | None = None,
    reduction: str = "sum",
    velocity: nn.Module | None = None,
) -> FlowSampler:
    """The digits policy: a Flow-SDE :class:`~torchrl_tmpo.modules.FlowSampler` over ``[1, 8, 8]`` images.

    Every argument but ``velocity`` is plain data, so that
    :func:`~torchrl_tmpo.trainers.save_policy` can record them as the ``config`` of
    :data:`DIGIT_POLICY_BUILDER` and :func:`~torchrl_tmpo.trainers.load_policy` rebuild the
    same architecture (LoRA adapters included) before loading the saved weights.

    Args:
        model: the velocity network, one of :data:`DIGIT_VELOCITY_MODELS`.

    Keyword Args:
        num_steps: denoising steps (every one stochastic).
        noise_level: Flow-SDE's noise level ``a``.
        lora_rank: add peft LoRA adapters of this rank to the transformer
            (:func:`~torchrl_tmpo.modules.add_lora_adapters`, which freezes every other
            parameter); None: no adapters, every parameter trainable.
        reduction: the log-density reduction over the pixels (``"sum"`` or ``"mean"``).
        velocity: the velocity network to wrap (e.g. a copy of a pre-trained one, of
            ``model``'s architecture), instead of a fresh ``digit_velocity(model)``.

    Returns:
        The ``FlowSampler`` (``policy.sample(prompts)`` -> ``(images, transitions)``).

    Raises:
        ValueError: ``model`` is unknown, ``lora_rank`` is given with ``model="mlp"`` (LoRA
            adapts a diffusers transformer) or is < 1, or ``num_steps`` / ``noise_level`` /
            ``reduction`` is out of range (the message names the argument).

    Examples:
        >>> import tempfile, torch
        >>> from torchrl_tmpo.trainers import load_policy, save_policy
        >>> _ = torch.manual_seed(0)
        >>> config = {"model": "mlp", "num_steps": 3, "noise_level": 0.7}
        >>> policy = digit_flow_policy(**config)
        >>> folder = save_policy(tempfile.mkdtemp(), policy, builder=DIGIT_POLICY_BUILDER, config=config)
        >>> loaded = load_policy(folder)
        >>> images, transitions = loaded.sample(torch.arange(10), generator=torch.Generator().manual_seed(0))
        >>> images.shape, transitions.batch_size
        (torch.Size([10, 1, 8, 8]), torch.Size([10, 3]))
        >>> same, _ = policy.sample(torch.arange(10), generator=torch.Generator().manual_seed(0))
        >>> torch.equal(images, same)
        True
        >>> digit_flow_policy("mlp", lora_rank=2)
        Traceback (most recent call last):
        ...
        ValueError: lora_rank=2 adapts a diffusers transformer: use model 'flux-tiny' or 'sd3-tiny', not 'mlp'.
    """
    if model not in DIGIT_VELOCITY_MODELS:
        raise ValueError(f"model must be one of {list(DIGIT_VELOCITY_MODELS)}, got {model!r}.")
    num_steps = check_integer("num_steps", num_steps, minimum=1)
    noise_level = check_number("noise_level", noise_level, minimum=0, strict=True)
    reduction = check_choice("reduction", reduction, ("sum", "mean"))
    if lora_rank is not None:
        lora_rank = check_integer("lora_rank", lora_rank, minimum=1)
        if model == "mlp":
            raise ValueError(f"lora_rank={lora_rank} adapts a diffusers transformer: use model 'flux-tiny' or "
                             "'sd3-tiny', not 'mlp'.")
    if velocity is None:
        velocity = digit_velocity(model)
    policy = FlowSampler(velocity, FlowSDE(noise_level), event_shape=DIGIT_IMAGE_SHAPE, num_steps=num_steps,
                         reduction=reduction)
    if lora_rank is not None:
        add_lora_adapters(policy, rank=lora_rank)
    return policy


def save_lora_adapter(policy: nn.Module, directory: str | os.PathLike, *, adapter_name: str = "default") -> Path:
    """Writes the LoRA adapter of ``policy``'s diffusers transformer in peft's format.

    ``directory/adapter_config.json`` (the adapter's ``peft.LoraConfig``, via its
    ``save_pretrained``) and ``directory/adapter_model.safetensors`` (the adapter weights as
    ``peft.get_peft_model_state_dict`` names them, which is what ``peft.set_peft_model_state_dict``
    and ``PeftModel.from_pretrained`` read back). The weights are written atomically, then the
    config.

    Args:
        policy: a module holding one :class:`~torchrl_tmpo.modules.DiffusersVelocity` whose
            transformer has the adapter (e.g. a :func:`digit_flow_policy` with ``lora_rank``).
        directory: the folder to write (created if needed).

    Keyword Args:
        adapter_name: the adapter's name in peft.

    Returns:
        The folder.

    Raises:
        ValueError: ``policy`` does not hold exactly one ``DiffusersVelocity``, or its
            transformer has no adapter named ``adapter_name``.

    Examples:
        >>> import pytest, tempfile, torch
        >>> _ = pytest.importorskip("diffusers")
        >>> peft = pytest.importorskip("peft")
        >>> _ = torch.manual_seed(0)
        >>> policy = digit_flow_policy("flux-tiny", num_steps=2, lora_rank=2)
        >>> folder = save_lora_adapter(policy, tempfile.mkdtemp())
        >>> sorted(path.name for path in folder.iterdir())
        ['adapter_config.json', 'adapter_model.safetensors']
        >>> peft.LoraConfig.from_pretrained(folder).r
        2
    """
    from peft import get_peft_model_state_dict

    velocities = [module for module in policy.modules() if isinstance(module, DiffusersVelocity)]
    if len(velocities) != 1:
        raise ValueError(f"save_lora_adapter needs a policy holding exactly one DiffusersVelocity; "
                         f"{type(policy).__name__} holds {len(velocities)}.")
    transformer = velocities[0].transformer
    configs = getattr(transformer, "peft_config", None) or {}
    if adapter_name not in configs:
        raise ValueError(f"the transformer has no LoRA adapter named {adapter_name!r} (its adapters: "
                         f"{sorted(configs)}); add one with add_lora_adapters or digit_flow_policy(lora_rank=...).")
    state = get_peft_model_state_dict(transformer, adapter_name=adapter_name)
    weights = {name: tensor.detach().cpu().contiguous().clone() for name, tensor in state.items()}
    directory = Path(directory)
    with atomic_file(directory / ADAPTER_WEIGHTS_FILE, "wb") as file:
        file.write(save(weights))
    configs[adapter_name].save_pretrained(str(directory))
    return directory


@torch.no_grad()
def sample_digit_evaluation(
    policy: nn.Module, samples_per_prompt: int, seed: int, device: torch.device | str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor, TensorDictBase]:
    """The evaluation samples of a digit policy: ``samples_per_prompt`` images of each digit, from fixed noise.

    The noise depends on ``seed`` only, so every policy of one seed is evaluated on the same noise.

    Args:
        policy: a digit policy (:func:`digit_flow_policy`), on ``device``.
        samples_per_prompt: images per digit.
        seed: the run's seed (the noise is seeded with ``EVALUATION_SEED_OFFSET + seed``).
        device: where the policy samples.

    Returns:
        ``(prompts, images, transitions)``: the digits ``[10 * n]`` (each repeated ``n`` times), the
        images ``[10 * n, 1, 8, 8]`` and the sampler's recorded transitions.

    Examples:
        >>> _ = torch.manual_seed(0)
        >>> policy = digit_flow_policy("mlp", num_steps=2)
        >>> prompts, images, _ = sample_digit_evaluation(policy, 3, seed=0)
        >>> prompts[:4].tolist(), tuple(images.shape)
        ([0, 0, 0, 1], (30, 1, 8, 8))
        >>> torch.equal(images, sample_digit_evaluation(policy, 3, seed=0)[1])  # the same noise
        True
    """
    samples_per_prompt = check_integer("samples_per_prompt", samples_per_prompt, minimum=1)
    prompts = torch.arange(DIGIT_NUM_CLASSES, device=device).repeat_interleave(samples_per_prompt)
    images, transitions = policy.sample(prompts, generator=seeded_generator(EVALUATION_SEED_OFFSET + seed, device))
    return prompts, images, transitions


def digit_diversity(images: torch.Tensor, correctness: nn.Module, samples_per_prompt: int) -> dict[str, float]:
    """The diversity of evaluation samples (:func:`sample_digit_evaluation`), per digit then averaged.

    Args:
        images: ``[10 * n, 1, 8, 8]``, the ``n`` images of each digit consecutive.
        correctness: a :class:`~torchrl_tmpo.rewards.DigitCorrectnessReward`, whose classifier's
            features give ``feature_diversity``.
        samples_per_prompt: ``n``.

    Returns:
        :func:`~torchrl_tmpo.metrics.diversity_summary` of the ten groups (``latent_diversity``,
        ``near_duplicate_rate`` at :data:`DIGIT_DUPLICATE_THRESHOLD`, ``feature_diversity``).

    Examples:
        >>> from torchrl_tmpo.envs import DigitClassifier
        >>> from torchrl_tmpo.rewards import DigitCorrectnessReward
        >>> correctness = DigitCorrectnessReward(DigitClassifier())  # untrained here, for shapes only
        >>> summary = digit_diversity(torch.zeros(20, 1, 8, 8), correctness, samples_per_prompt=2)
        >>> summary["latent_diversity"], summary["near_duplicate_rate"]  # identical images
        (0.0, 1.0)
    """
    groups = images.reshape(DIGIT_NUM_CLASSES, samples_per_prompt, *DIGIT_IMAGE_SHAPE)
    return diversity_summary(groups, correctness.features(groups), duplicate_threshold=DIGIT_DUPLICATE_THRESHOLD)
