"""Class-conditional diffusers transformers: labels -> ClassPromptEmbedding -> DiffusersVelocity."""

import pytest
import torch
from tensordict import TensorDict

diffusers = pytest.importorskip("diffusers")

from torchrl_tmpo.collectors import IndependentGroupCollector  # noqa: E402
from torchrl_tmpo.modules import (  # noqa: E402
    ClassPromptEmbedding,
    DiffusersVelocity,
    FlowSampler,
    FlowSDE,
)

NUM_CLASSES = 10


def tiny_flux() -> diffusers.FluxTransformer2DModel:
    torch.manual_seed(0)
    return diffusers.FluxTransformer2DModel(
        patch_size=1, in_channels=4, num_layers=1, num_single_layers=1, attention_head_dim=8,
        num_attention_heads=2, joint_attention_dim=32, pooled_projection_dim=16, axes_dims_rope=(2, 2, 4),
    )


def tiny_sd3() -> diffusers.SD3Transformer2DModel:
    torch.manual_seed(0)
    return diffusers.SD3Transformer2DModel(
        sample_size=8, patch_size=2, in_channels=1, num_layers=2, attention_head_dim=16, num_attention_heads=2,
        joint_attention_dim=32, caption_projection_dim=32, pooled_projection_dim=32, out_channels=1,
        pos_embed_max_size=8,
    )


@pytest.fixture(params=[tiny_flux, tiny_sd3], ids=["flux", "sd3"])
def conditioned(request):
    transformer = request.param()
    embedding = ClassPromptEmbedding.for_transformer(transformer, NUM_CLASSES, sequence_length=2)
    return DiffusersVelocity(transformer, cond_encoder=embedding), embedding


def test_embedding_rows_are_the_labels_parameters():
    embedding = ClassPromptEmbedding(NUM_CLASSES, 12, 5, sequence_length=3)
    labels = torch.tensor([4, 0, 4, 9])
    out = embedding(labels)
    assert out.batch_size == (4,)
    assert out["prompt_embeds"].shape == (4, 3, 12) and out["pooled_prompt_embeds"].shape == (4, 5)
    for row, label in enumerate(labels.tolist()):
        assert torch.equal(out["prompt_embeds"][row], embedding.prompt_embeds[label])
        assert torch.equal(out["pooled_prompt_embeds"][row], embedding.pooled_prompt_embeds[label])


def test_labelled_velocity_equals_the_transformer_on_the_embeddings(conditioned):
    net, embedding = conditioned
    plain = DiffusersVelocity(net.transformer)  # the same transformer, fed the embeddings by hand
    labels, x, t = torch.tensor([2, 7, 2]), torch.randn(3, 1, 8, 8), torch.tensor([0.9, 0.5, 0.1])
    by_hand = TensorDict(prompt_embeds=embedding.prompt_embeds[labels],
                         pooled_prompt_embeds=embedding.pooled_prompt_embeds[labels], batch_size=[3])
    with torch.no_grad():
        torch.testing.assert_close(net(x, t, labels), plain(x, t, by_hand))
        # The label also reads from a TensorDict condition, and [B, 1] labels are squeezed.
        torch.testing.assert_close(net(x, t, TensorDict(label=labels, batch_size=[3])), net(x, t, labels))
        torch.testing.assert_close(net(x, t, labels[:, None]), net(x, t, labels))


def test_the_class_changes_the_velocity_and_gradients_reach_the_embedding(conditioned):
    net, embedding = conditioned
    x, t = torch.randn(1, 1, 8, 8).expand(2, 1, 8, 8), torch.tensor([0.6, 0.6])
    velocity = net(x, t, torch.tensor([1, 8]))
    assert not torch.allclose(velocity[0], velocity[1])
    velocity.square().mean().backward()
    used = embedding.pooled_prompt_embeds.grad.abs().sum(-1)
    assert used[1] > 0 and used[8] > 0 and used[0] == 0  # only the classes in the batch
    assert embedding.prompt_embeds.grad[[1, 8]].abs().sum() > 0


def test_a_sampler_records_labels_and_rescores_them(conditioned):
    net, _ = conditioned
    sampler = FlowSampler(net, FlowSDE(0.7), event_shape=(1, 8, 8), num_steps=3, grid="shifted")
    labels = torch.tensor([3, 5])
    collector = IndependentGroupCollector(sampler, lambda x: x.mean((-1, -2, -3)), group_size=3, contexts=labels,
                                          generator=torch.Generator().manual_seed(0))
    batch = next(iter(collector))
    transitions = batch["transitions"]
    assert transitions["cond"].dtype == torch.long  # the labels, not the embeddings
    assert set(transitions["cond"][0].unique().tolist()) | set(transitions["cond"][1].unique().tolist()) == {3, 5}
    with torch.no_grad():
        assert torch.equal(sampler.log_prob(transitions), transitions["log_prob"])  # rescored bit for bit


def test_bad_labels_are_named():
    embedding = ClassPromptEmbedding(NUM_CLASSES, 8, 4)
    with pytest.raises(ValueError, match="label 10"):
        embedding(torch.tensor([1, 10]))
    with pytest.raises(ValueError, match="label -1"):
        embedding(torch.tensor([-1]))
    with pytest.raises(TypeError, match="integers.*float32"):
        embedding(torch.tensor([1.0]))
    with pytest.raises(ValueError, match=r"\[B\].*\(2, 3\)"):
        embedding(torch.zeros(2, 3, dtype=torch.long))
    with pytest.raises(KeyError, match="'label'"):
        embedding(TensorDict(digit=torch.zeros(2, dtype=torch.long), batch_size=[2]))
    with pytest.raises(ValueError, match=r"num_classes must be an integer >= 1, got 0\."):
        ClassPromptEmbedding(0, 8, 4)
    with pytest.raises(TypeError, match=r"sequence_length must be an integer, got 2.0 \(float\)\."):
        ClassPromptEmbedding(3, 8, 4, sequence_length=2.0)


def test_labels_without_an_encoder_are_refused_with_a_hint():
    net = DiffusersVelocity(tiny_flux())
    with pytest.raises(TypeError, match="cond_encoder=ClassPromptEmbedding"):
        net(torch.randn(2, 1, 8, 8), torch.rand(2), torch.tensor([1, 2]))
