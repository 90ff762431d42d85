"""LoRA through peft: adapters-only gradients, the adapter-disabled reference, the losses' reference check."""

import copy

import pytest
import torch
from torch import nn

diffusers = pytest.importorskip("diffusers")
peft = pytest.importorskip("peft")

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss  # noqa: E402
from torchrl_tmpo.collectors import IndependentGroupCollector  # noqa: E402
from torchrl_tmpo.modules import (  # noqa: E402
    AdapterDisabledReference,
    ClassPromptEmbedding,
    DiffusersVelocity,
    FlowSampler,
    FlowSDE,
    adapters_disabled,
    add_lora_adapters,
    lora_parameters,
)

RANK = 4
TARGETS = ("to_q", "to_k", "to_v", "to_out.0")


def tiny_flux() -> diffusers.FluxTransformer2DModel:
    return diffusers.FluxTransformer2DModel(
        patch_size=1, in_channels=4, num_layers=1, num_single_layers=1, attention_head_dim=8,
        num_attention_heads=2, joint_attention_dim=32, pooled_projection_dim=16, axes_dims_rope=(2, 2, 4),
    )


def tiny_sd3() -> diffusers.SD3Transformer2DModel:
    return diffusers.SD3Transformer2DModel(
        sample_size=8, patch_size=2, in_channels=1, num_layers=2, attention_head_dim=16, num_attention_heads=2,
        joint_attention_dim=32, caption_projection_dim=32, pooled_projection_dim=32, out_channels=1,
        pos_embed_max_size=8,
    )


def class_conditional_policy(make_transformer=tiny_flux) -> FlowSampler:
    torch.manual_seed(0)
    transformer = make_transformer()
    velocity = DiffusersVelocity(transformer, cond_encoder=ClassPromptEmbedding.for_transformer(transformer, 10))
    return FlowSampler(velocity, FlowSDE(0.7), event_shape=(1, 8, 8), num_steps=3, grid="shifted")


def collect(policy, seed=0):
    collector = IndependentGroupCollector(policy, lambda x: x.mean((-1, -2, -3)), group_size=4,
                                          contexts=torch.tensor([2, 7]), generator=torch.Generator().manual_seed(seed))
    return next(iter(collector))


def expected_lora_parameter_count(module: nn.Module) -> int:
    """r * (in + out) per adapted nn.Linear, counted on the model before LoRA."""
    return sum(RANK * (layer.in_features + layer.out_features) for name, layer in module.named_modules()
               if isinstance(layer, nn.Linear) and any(name == t or name.endswith("." + t) for t in TARGETS))


@pytest.fixture(params=[tiny_flux, tiny_sd3], ids=["flux", "sd3"])
def lora_policy(request):
    policy = class_conditional_policy(request.param)
    base = copy.deepcopy(policy)  # the pre-LoRA model, for comparisons only
    adapters = add_lora_adapters(policy, rank=RANK)
    return policy, base, adapters


def perturb_adapters(policy):
    """Moves every adapter off its zero start (as training would): the adapted model differs from the base."""
    generator = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for parameter in lora_parameters(policy):
            parameter.add_(0.3 * torch.randn(parameter.shape, generator=generator))


# ----------------------------------------------------------------- adapters and freezing

def test_only_the_adapters_are_trainable(lora_policy):
    policy, base, adapters = lora_policy
    assert sum(p.numel() for p in adapters) == expected_lora_parameter_count(base.velocity_net.transformer) > 0
    adapter_ids = {id(p) for p in adapters}
    for name, parameter in policy.named_parameters():
        assert parameter.requires_grad == (id(parameter) in adapter_ids), name
    # The base weights are untouched and, with lora_B = 0, the adapted model is the base one.
    batch = collect(base)
    with torch.no_grad():
        torch.testing.assert_close(policy.log_prob(batch["transitions"]), base.log_prob(batch["transitions"]))


LOSSES = {
    "matching_anchored": lambda policy, reference: TrajectoryMatchingLoss(
        policy, target="anchored", reference_actor=reference, beta=1.0),
    "flow_grpo_kl": lambda policy, reference: FlowGRPOLoss(policy, reference_actor=reference, kl_to_ref_coeff=0.5),
    "flow_grpo_kl_in_reward": lambda policy, reference: FlowGRPOLoss(
        policy, reference_actor=reference, kl_in_reward_coeff=0.5),
}


@pytest.mark.parametrize("loss_name", sorted(LOSSES))
@pytest.mark.parametrize("micro_batch", [None, 12])
def test_a_loss_backward_reaches_only_the_adapters(lora_policy, loss_name, micro_batch):
    policy, _, adapters = lora_policy
    perturb_adapters(policy)  # so that the KL to the reference and the lora_A gradients are not 0
    loss = LOSSES[loss_name](policy, AdapterDisabledReference(policy))
    loss.micro_batch = micro_batch
    batch = collect(policy)
    out = loss(batch)
    total = sum(value for key, value in out.items() if key.startswith("loss_"))
    total.backward()
    adapter_ids = {id(p) for p in adapters}
    for name, parameter in policy.named_parameters():
        if id(parameter) in adapter_ids:
            assert parameter.grad is not None, name
        else:
            assert parameter.grad is None, name
    assert sum(p.grad.abs().sum() for p in adapters) > 0
    # The reference was really the adapter-disabled model, which the perturbed actor is not.
    if "kl_to_ref" in out:
        assert out["kl_to_ref"] > 0
    else:
        reference_log_prob = batch["transitions", "reference_log_prob"]
        assert not torch.allclose(reference_log_prob, batch["transitions", "log_prob"], atol=1e-3)


# ----------------------------------------------------------------- the adapter-disabled reference

def test_reference_is_the_pre_lora_model_before_and_after_training(lora_policy):
    policy, base, _ = lora_policy
    reference = AdapterDisabledReference(policy)
    transitions = collect(base)["transitions"]
    with torch.no_grad():
        torch.testing.assert_close(reference.log_prob(transitions), base.log_prob(transitions))
    # Train the adapters for a few steps: the actor moves, the reference stays the pre-LoRA model.
    loss = TrajectoryMatchingLoss(policy, target="anchored", reference_actor=reference, beta=1.0)
    optimizer = torch.optim.Adam(lora_parameters(policy), lr=0.05)
    for seed in range(3):
        out = loss(collect(policy, seed))
        optimizer.zero_grad()
        out["loss_tm"].backward()
        optimizer.step()
    with torch.no_grad():
        trained, pre_lora = policy.log_prob(transitions), base.log_prob(transitions)
        assert not torch.allclose(trained, pre_lora, atol=1e-3)
        torch.testing.assert_close(reference.log_prob(transitions), pre_lora)
        torch.testing.assert_close(reference.log_prob(transitions, reduction="mean"),
                                   base.log_prob(transitions, reduction="mean"))
        for mine, theirs in zip(reference.transition_moments(transitions), base.transition_moments(transitions)):
            torch.testing.assert_close(mine, theirs)


def test_reference_restores_the_adapters_after_each_call(lora_policy):
    policy, _, adapters = lora_policy
    perturb_adapters(policy)
    reference = AdapterDisabledReference(policy)
    transitions = collect(policy)["transitions"]
    with torch.no_grad():
        adapted = policy.log_prob(transitions)
        reference.log_prob(transitions)
        torch.testing.assert_close(policy.log_prob(transitions), adapted)  # adapters on again
    layers = [m for m in policy.modules() if isinstance(m, peft.tuners.tuners_utils.BaseTunerLayer)]
    assert layers and not any(layer.disable_adapters for layer in layers)
    assert all(p.requires_grad for p in adapters)


def test_adapters_are_restored_when_the_reference_call_raises(lora_policy):
    policy, _, adapters = lora_policy
    adapters[0].requires_grad_(False)  # a user's own freezing is restored as it was, not reset

    def failing_log_prob(transitions, **kwargs):
        assert any(m.disable_adapters for m in policy.modules() if hasattr(m, "disable_adapters")
                   and isinstance(m, peft.tuners.tuners_utils.BaseTunerLayer))
        raise RuntimeError("boom")

    policy.log_prob = failing_log_prob
    with pytest.raises(RuntimeError, match="boom"):
        AdapterDisabledReference(policy).log_prob(None)
    layers = [m for m in policy.modules() if isinstance(m, peft.tuners.tuners_utils.BaseTunerLayer)]
    assert not any(layer.disable_adapters for layer in layers)
    assert [p.requires_grad for p in adapters] == [False] + [True] * (len(adapters) - 1)


def test_already_disabled_adapters_stay_disabled():
    policy = class_conditional_policy()
    add_lora_adapters(policy, rank=RANK)
    transformer = policy.velocity_net.transformer
    transformer.disable_adapters()
    with adapters_disabled(policy):
        pass
    layers = [m for m in policy.modules() if isinstance(m, peft.tuners.tuners_utils.BaseTunerLayer)]
    assert all(layer.disable_adapters for layer in layers)


def test_reference_holds_no_copy():
    policy = class_conditional_policy()
    adapters = add_lora_adapters(policy, rank=RANK)
    reference = AdapterDisabledReference(policy)
    assert reference.state_dict() == {} and list(reference.children()) == []
    adapter_ids = {id(p) for p in adapters}
    shared = {id(p) for p in reference.parameters()}
    assert shared == {id(p) for p in policy.parameters()} - adapter_ids
    loss = TrajectoryMatchingLoss(policy, target="anchored", reference_actor=reference)
    assert not any(key.startswith("reference_actor") for key in loss.state_dict())
    assert all(p.requires_grad for p in adapters)  # the loss did not freeze the shared model's adapters
    assert {id(p) for p in loss.parameters()} == {id(p) for p in policy.parameters()}


# ----------------------------------------------------------------- the losses' reference check

class SharingWrapper(nn.Module):
    """A reference that shares the actor's parameters without declaring itself a view."""

    def __init__(self, actor):
        super().__init__()
        self.actor = actor

    def log_prob(self, transitions, **kwargs):
        return self.actor.log_prob(transitions, **kwargs)


def test_undeclared_sharing_is_refused_with_the_way_out():
    policy = class_conditional_policy()
    add_lora_adapters(policy, rank=RANK)
    with pytest.raises(ValueError, match="shares parameters.*frozen_view_of = actor.*AdapterDisabledReference"):
        TrajectoryMatchingLoss(policy, target="anchored", reference_actor=SharingWrapper(policy))
    with pytest.raises(ValueError, match="shares parameters"):
        TrajectoryMatchingLoss(policy, target="anchored", reference_actor=policy)


def test_a_view_declared_for_another_actor_is_refused():
    policy = class_conditional_policy()
    add_lora_adapters(policy, rank=RANK)
    # A second actor around the same velocity network: it shares every parameter with ``policy``,
    # but the view declares itself a view of ``policy``, not of it.
    other = FlowSampler(policy.velocity_net, FlowSDE(0.7), event_shape=(1, 8, 8), num_steps=3)
    with pytest.raises(ValueError, match="shares parameters"):
        FlowGRPOLoss(other, reference_actor=AdapterDisabledReference(policy), kl_to_ref_coeff=0.1)


def test_a_view_sharing_trainable_parameters_is_refused():
    policy = class_conditional_policy()
    add_lora_adapters(policy, rank=RANK)
    embedding = policy.velocity_net.cond_encoder
    embedding.pooled_prompt_embeds.requires_grad_(True)  # unfrozen by hand: the reference would drift
    with pytest.raises(ValueError, match="trainable parameters.*pooled_prompt_embeds"):
        TrajectoryMatchingLoss(policy, target="anchored", reference_actor=AdapterDisabledReference(policy))


def test_bad_lora_input_is_named():
    with pytest.raises(ValueError, match=r"rank must be an integer >= 1, got 0\."):
        add_lora_adapters(class_conditional_policy(), rank=0)
    with pytest.raises(TypeError, match=r"rank must be an integer, got 2.0 \(float\)\."):
        add_lora_adapters(class_conditional_policy(), rank=2.0)
    with pytest.raises(ValueError, match="exactly one DiffusersVelocity.*holds 0"):
        add_lora_adapters(nn.Linear(2, 2), rank=2)
    with pytest.raises(ValueError, match="no peft adapter|has none"):
        AdapterDisabledReference(class_conditional_policy())
    with pytest.raises(ValueError, match="no peft adapter"), adapters_disabled(nn.Linear(2, 2)):
        pass
