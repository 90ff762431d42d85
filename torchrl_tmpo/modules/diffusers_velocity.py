"""Diffusers Flux / SD3 transformers as ``velocity = net(x, t, cond)`` networks.

The flow sampler calls its network on unpacked latents ``x`` of shape
``[B, C, H, W]``, a flow time ``t`` of shape ``[B]`` and a conditioning
TensorDict. :class:`DiffusersVelocity` turns that call into the one diffusers'
``FluxPipeline`` / ``StableDiffusion3Pipeline`` make on their transformer, so a
pretrained transformer predicts the same velocity inside our sampler as inside
its own pipeline.

Conventions (the same as ``FlowMatchEulerDiscreteScheduler``): ``t`` is the
scheduler's ``sigma``, ``x_t = (1 - t) * x_data + t * noise`` (``t = 1`` is
pure noise), and the returned velocity is ``noise - x_data``, so one Euler step
is ``x + (t_next - t) * velocity``.

diffusers is an optional dependency (``pip install torchrl-tmpo[diffusers]``):
it is imported only when a :class:`DiffusersVelocity` is built, so this module
imports without it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

if TYPE_CHECKING:
    from diffusers import FluxTransformer2DModel, SD3Transformer2DModel

__all__ = ["DiffusersVelocity", "latent_image_ids", "pack_latents", "unpack_latents"]

# FluxPipeline packs latents into 2x2 patches before its transformer (patch_size=1).
_FLUX_PACK = 2
# StableDiffusion3Pipeline feeds ``scheduler.timesteps = sigmas * num_train_timesteps``
# (1000 for every SD3 scheduler config), so the SD3 transformer expects that scale.
_SD3_TIMESTEP_SCALE = 1000.0
# The dtypes (and their --dtype names) DiffusersVelocity's autocast_dtype accepts.
_AUTOCAST_DTYPES = {"bfloat16": torch.bfloat16, "float16": torch.float16}


def _check_even_spatial(height: int, width: int, got: str) -> None:
    if height % _FLUX_PACK or width % _FLUX_PACK:
        raise ValueError(
            f"Flux packs latents into {_FLUX_PACK}x{_FLUX_PACK} patches, so height and width "
            f"must be even; got {got}."
        )


def pack_latents(x: torch.Tensor) -> torch.Tensor:
    """Packs latents into 2x2 patches, the layout of ``FluxPipeline._pack_latents``.

    Args:
        x: latents of shape ``[B, C, H, W]`` with even ``H`` and ``W``.

    Returns:
        A tensor of shape ``[B, (H // 2) * (W // 2), C * 4]``: one token per patch,
        patches in row-major order, each token laid out as ``(C, 2, 2)``.

    Raises:
        ValueError: if ``x`` is not 4-D or ``H`` or ``W`` is odd.

    Examples:
        >>> import torch
        >>> x = torch.randn(2, 4, 6, 8)
        >>> pack_latents(x).shape
        torch.Size([2, 12, 16])
        >>> torch.equal(unpack_latents(pack_latents(x), 6, 8), x)
        True
    """
    if x.ndim != 4:
        raise ValueError(f"Expected latents of shape [B, C, H, W]; got shape {tuple(x.shape)}.")
    batch, channels, height, width = x.shape
    _check_even_spatial(height, width, f"latents of shape {tuple(x.shape)}")
    patches = x.view(batch, channels, height // 2, 2, width // 2, 2)
    patches = patches.permute(0, 2, 4, 1, 3, 5)
    return patches.reshape(batch, (height // 2) * (width // 2), channels * 4)


def unpack_latents(packed: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Inverts :func:`pack_latents`.

    Unlike ``FluxPipeline._unpack_latents``, ``height`` and ``width`` are those of
    the latents (not of the decoded image), so no VAE scale factor is involved.

    Args:
        packed: tokens of shape ``[B, (height // 2) * (width // 2), C * 4]``.
        height: latent height ``H`` (even).
        width: latent width ``W`` (even).

    Returns:
        Latents of shape ``[B, C, height, width]``.

    Raises:
        ValueError: if ``height`` or ``width`` is odd or ``packed`` does not hold
            that many 2x2 patches.

    Examples:
        >>> import torch
        >>> packed = torch.randn(2, 12, 16)
        >>> unpack_latents(packed, 6, 8).shape
        torch.Size([2, 4, 6, 8])
    """
    _check_even_spatial(height, width, f"height={height}, width={width}")
    num_patches = (height // 2) * (width // 2)
    if packed.ndim != 3 or packed.shape[1] != num_patches or packed.shape[2] % 4:
        raise ValueError(
            f"Expected packed latents of shape [B, {num_patches}, C * 4] for a "
            f"{height}x{width} latent; got shape {tuple(packed.shape)}."
        )
    batch, _, packed_channels = packed.shape
    channels = packed_channels // 4
    patches = packed.view(batch, height // 2, width // 2, channels, 2, 2)
    patches = patches.permute(0, 3, 1, 4, 2, 5)
    return patches.reshape(batch, channels, height, width)


def latent_image_ids(
    height: int, width: int, device: torch.device | str | None, dtype: torch.dtype
) -> torch.Tensor:
    """Rotary position ids of the packed latent tokens, as ``FluxPipeline`` builds them.

    Row ``i`` is ``(0, row, column)`` of token ``i`` of :func:`pack_latents` on the
    ``(height // 2) x (width // 2)`` patch grid. This equals
    ``FluxPipeline._prepare_latent_image_ids(B, height // 2, width // 2, device, dtype)``;
    like :func:`unpack_latents`, it takes the latent ``height`` and ``width``.

    Args:
        height: latent height ``H`` (even).
        width: latent width ``W`` (even).
        device: device of the returned ids.
        dtype: dtype of the returned ids.

    Returns:
        A tensor of shape ``[(height // 2) * (width // 2), 3]``.

    Raises:
        ValueError: if ``height`` or ``width`` is odd.

    Examples:
        >>> import torch
        >>> latent_image_ids(4, 6, "cpu", torch.float32)[:4].tolist()
        [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 1.0, 0.0]]
    """
    _check_even_spatial(height, width, f"height={height}, width={width}")
    rows, cols = height // 2, width // 2
    ids = torch.zeros(rows, cols, 3)
    ids[..., 1] = torch.arange(rows)[:, None]
    ids[..., 2] = torch.arange(cols)[None, :]
    return ids.reshape(rows * cols, 3).to(device=device, dtype=dtype)


class DiffusersVelocity(nn.Module):
    """Wraps a diffusers Flux or SD3 transformer as ``velocity = net(x, t, cond)``.

    The call reproduces what the diffusers pipeline does around its transformer:

    * Flux (``FluxTransformer2DModel``): packs ``x`` into 2x2 patches, builds the
      image and (all-zero) text position ids, passes ``timestep=t`` (the pipeline
      passes ``scheduler.timesteps / 1000``, i.e. ``sigma``; the transformer rescales
      by 1000 itself), the embedded ``guidance`` when the transformer is
      guidance-distilled, and unpacks the prediction.
    * SD3 (``SD3Transformer2DModel``): passes ``x`` unpacked and
      ``timestep=1000 * t`` (the pipeline passes ``scheduler.timesteps``, i.e.
      ``sigma * 1000``).

    The prediction is the flow-matching velocity ``noise - x_data`` in the
    convention ``x_t = (1 - t) * x_data + t * noise``, so an Euler step from ``t``
    to ``t_next`` is ``x + (t_next - t) * velocity``, as in
    ``FlowMatchEulerDiscreteScheduler.step``. Classifier-free guidance (two calls
    per step) is left to the caller.

    Args:
        transformer: a ``FluxTransformer2DModel`` or ``SD3Transformer2DModel``; it
            becomes a submodule, so its parameters are this module's parameters.
        guidance: the embedded guidance scale of guidance-distilled Flux models
            (``guidance_embeds=True``, e.g. FLUX.1-dev; the pipeline's default is
            3.5). Required for those, and must be ``None`` for the others.
        prompt_embeds_key: key in ``cond`` of the text token embeddings,
            ``[B, S, joint_attention_dim]``.
        pooled_prompt_embeds_key: key in ``cond`` of the pooled text embedding,
            ``[B, pooled_projection_dim]``.
        cond_encoder: optional module applied to ``cond`` first, returning the TensorDict of
            both embeddings (e.g. :class:`~torchrl_tmpo.modules.ClassPromptEmbedding`, which
            maps class labels ``[B]`` to learned embeddings: a class-conditional model whose
            "prompt" is the class). It becomes a submodule, trained with the transformer.
        autocast_dtype: run the transformer under ``torch.autocast`` to this dtype
            (``torch.bfloat16`` or ``torch.float16``, or the ``--dtype`` names ``"bfloat16"``,
            ``"float16"``, ``"float32"``) on the latents' device; the
            velocity is returned in the latents' dtype (float32 for a float32 sampler), so the
            sampler's log-densities and a loss's group statistics stay in float32. ``None`` (or
            float32): no autocast. A plain attribute (not in the state dict): it may be changed
            after construction, and a saved policy loads with the default.

    Raises:
        ImportError: if diffusers is not installed.
        TypeError: if ``transformer`` is neither a Flux nor an SD3 transformer.
        ValueError: if ``guidance`` is missing for a guidance-distilled Flux model
            or given to a model without a guidance embedding, or if the
            transformer does not predict as many channels as it reads, or if
            ``autocast_dtype`` is not a half-precision dtype.

    Examples:
        >>> import pytest
        >>> diffusers = pytest.importorskip("diffusers")  # optional extra
        >>> import torch
        >>> from tensordict import TensorDict
        >>> _ = torch.manual_seed(0)
        >>> transformer = diffusers.FluxTransformer2DModel(
        ...     patch_size=1, in_channels=16, num_layers=1, num_single_layers=1,
        ...     attention_head_dim=8, num_attention_heads=2, joint_attention_dim=32,
        ...     pooled_projection_dim=16, axes_dims_rope=(2, 2, 4),
        ... )
        >>> net = DiffusersVelocity(transformer)
        >>> x = torch.randn(2, 4, 6, 8)  # Flux reads C * 4 = in_channels packed channels
        >>> t = torch.tensor([1.0, 0.5])
        >>> cond = TensorDict(
        ...     prompt_embeds=torch.randn(2, 5, 32),  # [B, S, joint_attention_dim]
        ...     pooled_prompt_embeds=torch.randn(2, 16),  # [B, pooled_projection_dim]
        ...     batch_size=[2],
        ... )
        >>> velocity = net(x, t, cond)
        >>> velocity.shape
        torch.Size([2, 4, 6, 8])
        >>> x_next = x + (0.25 - t).view(-1, 1, 1, 1) * velocity  # one Euler step
        >>> net.autocast_dtype = torch.bfloat16  # the transformer in bfloat16, the velocity in float32
        >>> half = net(x, t, cond)
        >>> half.dtype, bool(torch.isfinite(half).all())
        (torch.float32, True)
    """

    def __init__(
        self,
        transformer: FluxTransformer2DModel | SD3Transformer2DModel,
        *,
        guidance: float | None = None,
        prompt_embeds_key: NestedKey = "prompt_embeds",
        pooled_prompt_embeds_key: NestedKey = "pooled_prompt_embeds",
        cond_encoder: nn.Module | None = None,
        autocast_dtype: torch.dtype | str | None = None,
    ) -> None:
        super().__init__()
        try:
            from diffusers import FluxTransformer2DModel, SD3Transformer2DModel
        except ImportError as err:
            raise ImportError(
                "DiffusersVelocity needs diffusers: pip install 'torchrl-tmpo[diffusers]'."
            ) from err

        if isinstance(transformer, FluxTransformer2DModel):
            self.is_flux = True
        elif isinstance(transformer, SD3Transformer2DModel):
            self.is_flux = False
        else:
            raise TypeError(
                "DiffusersVelocity wraps a diffusers FluxTransformer2DModel or "
                f"SD3Transformer2DModel; got {type(transformer).__name__}."
            )

        config = transformer.config
        patch_size = config.patch_size
        # The velocity must be shaped like x, so the model must predict every channel it reads.
        out_channels = transformer.out_channels
        if self.is_flux:
            out_channels *= patch_size * patch_size
        if out_channels != config.in_channels:
            raise ValueError(
                f"The transformer reads {config.in_channels} channels but predicts "
                f"{out_channels}; a velocity network must predict as many channels as it reads."
            )

        needs_guidance = self.is_flux and config.guidance_embeds
        if needs_guidance and guidance is None:
            raise ValueError(
                "This Flux transformer is guidance-distilled (guidance_embeds=True): pass "
                "DiffusersVelocity(..., guidance=<scale>), e.g. guidance=3.5 as FluxPipeline does."
            )
        if not needs_guidance and guidance is not None:
            raise ValueError(
                f"guidance={guidance} was given, but this transformer has no guidance "
                "embedding (only Flux with guidance_embeds=True has one)."
            )

        self.transformer = transformer
        self.guidance = guidance
        self.prompt_embeds_key = prompt_embeds_key
        self.pooled_prompt_embeds_key = pooled_prompt_embeds_key
        self.cond_encoder = cond_encoder
        self.autocast_dtype = autocast_dtype
        # Unpacked latent channels: Flux packs C channels into C * 4 before the transformer.
        self.latent_channels = config.in_channels
        if self.is_flux:
            self.latent_channels //= _FLUX_PACK**2

    @property
    def autocast_dtype(self) -> torch.dtype | None:
        """The transformer's autocast dtype (``torch.bfloat16`` / ``torch.float16``), or None: no autocast."""
        return self._autocast_dtype

    @autocast_dtype.setter
    def autocast_dtype(self, dtype: torch.dtype | str | None) -> None:
        if isinstance(dtype, str):
            dtype = None if dtype == "float32" else _AUTOCAST_DTYPES.get(dtype, dtype)
        if dtype == torch.float32:
            dtype = None
        if dtype is not None and dtype not in _AUTOCAST_DTYPES.values():
            raise ValueError(f"autocast_dtype must be torch.bfloat16, torch.float16 or None (float32), got {dtype!r}.")
        self._autocast_dtype = dtype

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: TensorDictBase | torch.Tensor) -> torch.Tensor:
        """Predicts the velocity ``noise - x_data`` at ``(x, t)``.

        Args:
            x: latents ``[B, C, H, W]``.
            t: flow time / sigma in ``[0, 1]``, shape ``[B]`` (a scalar is broadcast).
            cond: TensorDict with batch ``[B]`` holding the prompt embeddings
                under ``prompt_embeds_key`` and ``pooled_prompt_embeds_key``; with a
                ``cond_encoder``, whatever it reads (e.g. class labels ``[B]``).

        Returns:
            The velocity, shaped like ``x``, in ``x``'s dtype (also under ``autocast_dtype``).

        Raises:
            ValueError: if ``x``, ``t`` or the embeddings have the wrong shape, or a
                conditioning key is missing from ``cond``.
        """
        self._check_latents(x)
        batch = x.shape[0]
        if t.ndim == 0:
            t = t.expand(batch)
        if t.shape != (batch,):
            raise ValueError(
                f"Expected t of shape [{batch}] for latents of shape {tuple(x.shape)}; "
                f"got shape {tuple(t.shape)}."
            )
        if self.cond_encoder is not None:
            cond = self.cond_encoder(cond)
        prompt_embeds, pooled_prompt_embeds = self._read_cond(cond, batch)
        if self._autocast_dtype is None:
            return self._velocity(x, t, prompt_embeds, pooled_prompt_embeds)
        with torch.autocast(device_type=x.device.type, dtype=self._autocast_dtype):
            velocity = self._velocity(x, t, prompt_embeds, pooled_prompt_embeds)
        return velocity.to(x.dtype)

    def _velocity(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        prompt_embeds: torch.Tensor,
        pooled_prompt_embeds: torch.Tensor,
    ) -> torch.Tensor:
        if self.is_flux:
            return self._flux_velocity(x, t, prompt_embeds, pooled_prompt_embeds)
        return self.transformer(
            hidden_states=x,
            # The pipeline's timesteps are float32 even for half-precision models.
            timestep=t.to(torch.float32) * _SD3_TIMESTEP_SCALE,
            encoder_hidden_states=prompt_embeds,
            pooled_projections=pooled_prompt_embeds,
            return_dict=False,
        )[0]

    def _flux_velocity(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        prompt_embeds: torch.Tensor,
        pooled_prompt_embeds: torch.Tensor,
    ) -> torch.Tensor:
        batch, _, height, width = x.shape
        guidance = None
        if self.guidance is not None:
            guidance = torch.full((batch,), self.guidance, device=x.device, dtype=torch.float32)
        # Text tokens all sit at position (0, 0, 0), as FluxPipeline.encode_prompt builds them.
        text_ids = torch.zeros(prompt_embeds.shape[1], 3, device=x.device, dtype=x.dtype)
        packed_velocity = self.transformer(
            hidden_states=pack_latents(x),
            # FluxPipeline passes scheduler.timesteps / 1000 == sigma; the model rescales by 1000.
            timestep=t.to(x.dtype),
            guidance=guidance,
            pooled_projections=pooled_prompt_embeds,
            encoder_hidden_states=prompt_embeds,
            txt_ids=text_ids,
            img_ids=latent_image_ids(height, width, x.device, x.dtype),
            return_dict=False,
        )[0]
        return unpack_latents(packed_velocity, height, width)

    def _check_latents(self, x: torch.Tensor) -> None:
        if x.ndim != 4 or x.shape[1] != self.latent_channels:
            packing = " (packed into C * 4 by Flux)" if self.is_flux else ""
            raise ValueError(
                f"Expected latents of shape [B, {self.latent_channels}, H, W] for a transformer "
                f"with in_channels={self.transformer.config.in_channels}{packing}; "
                f"got shape {tuple(x.shape)}."
            )
        height, width = x.shape[-2:]
        if self.is_flux:
            _check_even_spatial(height, width, f"latents of shape {tuple(x.shape)}")
        else:
            patch_size = self.transformer.config.patch_size
            if height % patch_size or width % patch_size:
                raise ValueError(
                    f"SD3 patchifies latents by patch_size={patch_size}, so height and width "
                    f"must be multiples of it; got latents of shape {tuple(x.shape)}."
                )

    def _read_cond(self, cond: TensorDictBase, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        if not isinstance(cond, TensorDictBase):
            raise TypeError(
                f"cond must be a TensorDict holding {self.prompt_embeds_key!r} and "
                f"{self.pooled_prompt_embeds_key!r}; got {type(cond).__name__}. To condition on class "
                "labels, pass DiffusersVelocity(..., cond_encoder=ClassPromptEmbedding(...))."
            )
        config = self.transformer.config
        expected = (
            (self.prompt_embeds_key, 3, config.joint_attention_dim, "[B, S, joint_attention_dim]"),
            (
                self.pooled_prompt_embeds_key,
                2,
                config.pooled_projection_dim,
                "[B, pooled_projection_dim]",
            ),
        )
        embeds = []
        for key, ndim, feature_dim, layout in expected:
            value = cond.get(key, None)
            if value is None:
                present = sorted(map(str, cond.keys(include_nested=True, leaves_only=True)))
                raise ValueError(f"cond has no entry {key!r}; its keys are {present}.")
            if value.ndim != ndim or value.shape[0] != batch or value.shape[-1] != feature_dim:
                raise ValueError(
                    f"Expected cond[{key!r}] of shape {layout} with B={batch} and last dim "
                    f"{feature_dim}; got shape {tuple(value.shape)}."
                )
            embeds.append(value)
        return embeds[0], embeds[1]
