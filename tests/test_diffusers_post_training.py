"""One post-training iteration through DiffusersVelocity on a tiny random Flux transformer."""

import pytest
import torch
from tensordict import TensorDict

diffusers = pytest.importorskip("diffusers")

from torchrl_tmpo import TrajectoryMatchingLoss  # noqa: E402
from torchrl_tmpo.collectors import IndependentGroupCollector  # noqa: E402
from torchrl_tmpo.modules import DiffusersVelocity, FlowSampler, FlowSDE  # noqa: E402


@pytest.mark.parametrize("score_reduction", ["sum", "mean"])
def test_one_iteration_of_tmpo_through_a_tiny_flux(score_reduction):
    torch.manual_seed(0)
    transformer = diffusers.FluxTransformer2DModel(
        patch_size=1, in_channels=16, num_layers=1, num_single_layers=1, attention_head_dim=8,
        num_attention_heads=2, joint_attention_dim=32, pooled_projection_dim=16, axes_dims_rope=(2, 2, 4),
    )
    sampler = FlowSampler(DiffusersVelocity(transformer), FlowSDE(0.7), event_shape=(4, 8, 8), num_steps=4,
                          grid="shifted", stochastic_steps=[0, 1], reduction=score_reduction)
    prompts = TensorDict({"prompt_embeds": torch.randn(2, 6, 32), "pooled_prompt_embeds": torch.randn(2, 16)}, [2])
    groups = next(iter(IndependentGroupCollector(sampler, lambda x: -x.abs().mean((-1, -2, -3)), group_size=3,
                                                 contexts=prompts, generator=torch.Generator().manual_seed(1))))
    assert groups["transitions"].batch_size == (2, 6)
    torch.testing.assert_close(sampler.log_prob(groups["transitions"]), groups["transitions", "log_prob"],
                               atol=1e-4, rtol=1e-5)
    loss = TrajectoryMatchingLoss(sampler, beta=1.0, score_reduction=score_reduction)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in transformer.parameters()]
    out = loss(groups)
    assert torch.isfinite(out["loss_tm"]) and out["loss_tm"] > 0
    optimizer.zero_grad()
    out["loss_tm"].backward()
    optimizer.step()
    changed = sum(not torch.equal(b, p) for b, p in zip(before, transformer.parameters()))
    assert changed > len(before) // 2
