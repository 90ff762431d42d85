"""DiffusersVelocity against diffusers itself: pipeline helpers, transformer calls, scheduler."""

import pytest

diffusers = pytest.importorskip("diffusers")

import torch  # noqa: E402
from diffusers import (  # noqa: E402
    FlowMatchEulerDiscreteScheduler,
    FluxPipeline,
    FluxTransformer2DModel,
    SD3Transformer2DModel,
)
from tensordict import TensorDict  # noqa: E402

from torchrl_tmpo.modules.diffusers_velocity import (  # noqa: E402
    DiffusersVelocity,
    latent_image_ids,
    pack_latents,
    unpack_latents,
)

BATCH, SEQ, JOINT_DIM, POOLED_DIM = 2, 5, 32, 16
GUIDANCE = 3.5


def tiny_flux(guidance_embeds: bool = False) -> FluxTransformer2DModel:
    torch.manual_seed(0)
    return FluxTransformer2DModel(
        patch_size=1,
        in_channels=16,  # 4 latent channels, packed 2x2
        num_layers=1,
        num_single_layers=1,
        attention_head_dim=8,
        num_attention_heads=2,
        joint_attention_dim=JOINT_DIM,
        pooled_projection_dim=POOLED_DIM,
        guidance_embeds=guidance_embeds,
        axes_dims_rope=(2, 2, 4),  # sums to attention_head_dim
    )


def tiny_sd3() -> SD3Transformer2DModel:
    torch.manual_seed(0)
    return SD3Transformer2DModel(
        sample_size=8,
        patch_size=2,
        in_channels=4,
        num_layers=1,
        attention_head_dim=8,
        num_attention_heads=2,
        joint_attention_dim=JOINT_DIM,
        caption_projection_dim=16,
        pooled_projection_dim=POOLED_DIM,
        out_channels=4,
        pos_embed_max_size=16,
    )


def make_cond() -> TensorDict:
    generator = torch.Generator().manual_seed(1)
    return TensorDict(
        prompt_embeds=torch.randn(BATCH, SEQ, JOINT_DIM, generator=generator),
        pooled_prompt_embeds=torch.randn(BATCH, POOLED_DIM, generator=generator),
        batch_size=[BATCH],
    )


def scheduler_step(index: int, shift: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The (timestep, sigma) a pipeline's scheduler gives at step ``index`` of 4."""
    scheduler = FlowMatchEulerDiscreteScheduler(shift=shift)
    scheduler.set_timesteps(4)
    return scheduler.timesteps[index].expand(BATCH), scheduler.sigmas[index].expand(BATCH)


@pytest.mark.parametrize("shape", [(2, 4, 6, 8), (1, 16, 2, 4)])
def test_pack_matches_flux_pipeline_and_round_trips(shape):
    x = torch.randn(shape)
    expected = FluxPipeline._pack_latents(x, *shape)
    assert torch.equal(pack_latents(x), expected)
    assert torch.equal(unpack_latents(pack_latents(x), *shape[-2:]), x)


def test_unpack_matches_flux_pipeline():
    packed = torch.randn(2, 12, 16)
    # FluxPipeline._unpack_latents takes the image size; vae_scale_factor=1 makes it the latent one.
    expected = FluxPipeline._unpack_latents(packed, 6, 8, vae_scale_factor=1)
    assert torch.equal(unpack_latents(packed, 6, 8), expected)


def test_latent_image_ids_match_flux_pipeline():
    height, width = 6, 10
    expected = FluxPipeline._prepare_latent_image_ids(
        BATCH, height // 2, width // 2, "cpu", torch.float64
    )
    ids = latent_image_ids(height, width, "cpu", torch.float64)
    assert ids.dtype == torch.float64
    assert torch.equal(ids, expected)


@pytest.mark.parametrize("guidance_embeds", [False, True])
def test_flux_matches_pipeline_transformer_call(guidance_embeds):
    transformer = tiny_flux(guidance_embeds)
    net = DiffusersVelocity(transformer, guidance=GUIDANCE if guidance_embeds else None)
    cond = make_cond()
    x = torch.randn(BATCH, 4, 6, 8)
    timestep, sigma = scheduler_step(1, shift=3.0)

    # What FluxPipeline.__call__ does around its transformer, written out by hand.
    guidance = torch.full([1], GUIDANCE, dtype=torch.float32).expand(BATCH)
    with torch.no_grad():
        expected_packed = transformer(
            hidden_states=FluxPipeline._pack_latents(x, BATCH, 4, 6, 8),
            timestep=timestep.to(x.dtype) / 1000,
            guidance=guidance if guidance_embeds else None,
            pooled_projections=cond["pooled_prompt_embeds"],
            encoder_hidden_states=cond["prompt_embeds"],
            txt_ids=torch.zeros(SEQ, 3),
            img_ids=FluxPipeline._prepare_latent_image_ids(BATCH, 3, 4, "cpu", x.dtype),
            return_dict=False,
        )[0]
        velocity = net(x, sigma, cond)
    expected = FluxPipeline._unpack_latents(expected_packed, 6, 8, vae_scale_factor=1)
    assert velocity.shape == x.shape
    torch.testing.assert_close(velocity, expected)


def test_sd3_matches_pipeline_transformer_call():
    transformer = tiny_sd3()
    net = DiffusersVelocity(transformer)
    cond = make_cond()
    x = torch.randn(BATCH, 4, 8, 6)
    timestep, sigma = scheduler_step(1, shift=3.0)

    # StableDiffusion3Pipeline.__call__ passes the scheduler's timesteps unchanged.
    with torch.no_grad():
        expected = transformer(
            hidden_states=x,
            timestep=timestep,
            encoder_hidden_states=cond["prompt_embeds"],
            pooled_projections=cond["pooled_prompt_embeds"],
            return_dict=False,
        )[0]
        velocity = net(x, sigma, cond)
    assert velocity.shape == x.shape
    torch.testing.assert_close(velocity, expected)


def test_euler_step_matches_scheduler_step():
    """The sampler's step x + (t_next - t) * v is the scheduler's step on the same output."""
    net = DiffusersVelocity(tiny_sd3())
    scheduler = FlowMatchEulerDiscreteScheduler(shift=3.0)
    scheduler.set_timesteps(4)
    x = torch.randn(BATCH, 4, 8, 8)
    sigma, sigma_next = scheduler.sigmas[0], scheduler.sigmas[1]
    with torch.no_grad():
        velocity = net(x, sigma.expand(BATCH), make_cond())
    expected = scheduler.step(velocity, scheduler.timesteps[0], x, return_dict=False)[0]
    torch.testing.assert_close(x + (sigma_next - sigma) * velocity, expected)


@pytest.mark.parametrize("make_transformer", [tiny_flux, tiny_sd3], ids=["flux", "sd3"])
def test_gradients_reach_transformer(make_transformer):
    net = DiffusersVelocity(make_transformer())
    x = torch.randn(BATCH, net.latent_channels, 4, 4)
    net(x, torch.tensor([0.9, 0.3]), make_cond()).square().mean().backward()
    transformer = net.transformer
    # First and last layers: the gradient has crossed the whole transformer.
    first = transformer.x_embedder if net.is_flux else transformer.pos_embed.proj
    for layer in (first, transformer.proj_out):
        assert layer.weight.grad is not None
        assert layer.weight.grad.abs().sum() > 0


def test_guidance_distilled_flux_requires_guidance():
    with pytest.raises(ValueError, match="guidance"):
        DiffusersVelocity(tiny_flux(guidance_embeds=True))


def test_guidance_rejected_without_guidance_embedding():
    with pytest.raises(ValueError, match="no guidance"):
        DiffusersVelocity(tiny_sd3(), guidance=GUIDANCE)


def test_odd_height_raises_naming_shape():
    net = DiffusersVelocity(tiny_flux())
    x = torch.randn(BATCH, 4, 5, 6)
    with pytest.raises(ValueError, match=r"\(2, 4, 5, 6\)"):
        net(x, torch.rand(BATCH), make_cond())


@pytest.mark.parametrize("make_transformer", [tiny_flux, tiny_sd3], ids=["flux", "sd3"])
def test_wrong_channel_count_raises_naming_shape(make_transformer):
    net = DiffusersVelocity(make_transformer())
    x = torch.randn(BATCH, 3, 4, 4)
    with pytest.raises(ValueError, match=r"\(2, 3, 4, 4\)"):
        net(x, torch.rand(BATCH), make_cond())


@pytest.mark.parametrize("missing", ["prompt_embeds", "pooled_prompt_embeds"])
def test_missing_cond_key_raises_naming_key(missing):
    net = DiffusersVelocity(tiny_flux())
    cond = make_cond().exclude(missing)
    with pytest.raises(ValueError, match=missing):
        net(torch.randn(BATCH, 4, 4, 4), torch.rand(BATCH), cond)


def test_custom_cond_keys():
    net = DiffusersVelocity(
        tiny_flux(),
        prompt_embeds_key=("text", "tokens"),
        pooled_prompt_embeds_key=("text", "pooled"),
    )
    cond = make_cond()
    renamed = TensorDict(
        text=TensorDict(
            tokens=cond["prompt_embeds"],
            pooled=cond["pooled_prompt_embeds"],
            batch_size=[BATCH],
        ),
        batch_size=[BATCH],
    )
    default_net = DiffusersVelocity(net.transformer)
    x, t = torch.randn(BATCH, 4, 4, 4), torch.rand(BATCH)
    with torch.no_grad():
        torch.testing.assert_close(net(x, t, renamed), default_net(x, t, cond))


# bfloat16 autocast against float32, relative L2 error of the velocity: measured on CPU (torch 2.13) at most
# 2.2e-2 (the digits' flux-tiny, 5 seeds x 16 latents; sd3-tiny 9.4e-3; these tiny transformers below 1e-2),
# float16 at most 2.7e-3. The bounds leave about 2x.
AUTOCAST_RELATIVE_TOLERANCE = {torch.bfloat16: 5e-2, torch.float16: 1e-2}


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16], ids=["bfloat16", "float16"])
@pytest.mark.parametrize("make_transformer", [tiny_flux, tiny_sd3], ids=["flux", "sd3"])
def test_autocast_velocity_is_float32_finite_and_close_to_the_float32_one(make_transformer, dtype):
    net = DiffusersVelocity(make_transformer())
    x, t, cond = torch.randn(BATCH, net.latent_channels, 4, 4), torch.tensor([0.9, 0.3]), make_cond()
    full = net(x, t, cond)
    net.autocast_dtype = dtype
    half = net(x, t, cond)
    assert half.dtype == torch.float32 and torch.isfinite(half).all()
    relative = ((half - full).norm() / full.norm()).item()
    assert 0.0 < relative < AUTOCAST_RELATIVE_TOLERANCE[dtype], relative  # it did run in half precision
    half.square().mean().backward()  # and trains: the gradient reaches the float32 parameters
    assert net.transformer.proj_out.weight.grad.dtype == torch.float32


def test_digit_transformers_under_bfloat16_autocast_stay_close_to_float32():
    from torchrl_tmpo.experiments.t2i_digits import digit_velocity

    for model in ("flux-tiny", "sd3-tiny"):
        torch.manual_seed(0)
        net = digit_velocity(model)
        x, t, labels = torch.randn(16, 1, 8, 8), torch.rand(16), torch.arange(16) % 10
        full = net(x, t, labels)
        net.autocast_dtype = "bfloat16"  # the --dtype name
        half = net(x, t, labels)
        assert net.autocast_dtype is torch.bfloat16 and half.dtype == torch.float32
        relative = ((half - full).norm() / full.norm()).item()
        assert relative < AUTOCAST_RELATIVE_TOLERANCE[torch.bfloat16], (model, relative)


def test_autocast_dtype_is_not_saved_and_refuses_other_dtypes():
    net = DiffusersVelocity(tiny_sd3(), autocast_dtype=torch.bfloat16)
    plain = DiffusersVelocity(tiny_sd3())
    assert net.state_dict().keys() == plain.state_dict().keys()
    for no_autocast in (torch.float32, "float32", None):
        net.autocast_dtype = no_autocast
        assert net.autocast_dtype is None
    with pytest.raises(ValueError, match="autocast_dtype"):
        DiffusersVelocity(tiny_sd3(), autocast_dtype=torch.float64)
