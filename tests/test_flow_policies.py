"""Transition kernels, FlowSampler, velocity nets and flow-matching BC."""

import copy
import math

import hypothesis.strategies as st
import pytest
import torch
from hypothesis import given, settings
from tensordict import TensorDict

from torchrl_tmpo import TrajectoryMatchingLoss
from torchrl_tmpo.collectors import IndependentGroupCollector
from torchrl_tmpo.modules import (
    DDIM,
    EulerODE,
    FlowNoise,
    FlowSampler,
    FlowSDE,
    MLPVelocity,
    NoiseHead,
    gaussian_log_prob,
    time_grid,
)
from torchrl_tmpo.objectives import FlowMatchingBCLoss


def _kernel(name, num_steps):
    if name == "flow_sde":
        return FlowSDE(noise_level=0.7), EulerODE(), None
    if name == "flow_noise":
        return FlowNoise(NoiseHead((2,), hidden=16), sigma_min=0.05, sigma_max=0.6), EulerODE(), None
    # DDIM's last step (to alpha_bar = 1) has zero variance: keep it deterministic.
    return DDIM(eta=1.0), DDIM(eta=0.0), list(range(num_steps - 1))


def _sampler(name, num_steps=8, seed=0, **kwargs):
    torch.manual_seed(seed)
    kernel, solver, steps = _kernel(name, num_steps)
    return FlowSampler(MLPVelocity(2, hidden=32), kernel, solver=solver, stochastic_steps=steps,
                       event_shape=(2,), num_steps=num_steps, **kwargs)


KERNELS = ["flow_sde", "flow_noise", "ddim"]


@pytest.mark.parametrize("name", KERNELS)
@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_recomputed_log_prob_equals_sampling_time(name, reduction):
    sampler = _sampler(name, reduction=reduction)
    _, transitions = sampler.sample(batch_size=64, generator=torch.Generator().manual_seed(1))
    assert torch.equal(sampler.log_prob(transitions), transitions["log_prob"])
    # The on-policy importance ratio is exactly 1.
    ratio = torch.exp(sampler.log_prob(transitions) - transitions["log_prob"])
    assert torch.equal(ratio, torch.ones_like(ratio))


@pytest.mark.parametrize("name", KERNELS)
def test_log_density_equals_torch_distributions_normal(name):
    sampler = _sampler(name)
    _, transitions = sampler.sample(batch_size=16, generator=torch.Generator().manual_seed(2))
    mean, std = sampler.transition_moments(transitions)
    expected = torch.distributions.Normal(mean, std).log_prob(transitions["x_next"]).sum(-1)
    torch.testing.assert_close(sampler.log_prob(transitions), expected, atol=1e-5, rtol=1e-5)
    expected_mean = torch.distributions.Normal(mean, std).log_prob(transitions["x_next"]).mean(-1)
    torch.testing.assert_close(sampler.log_prob(transitions, reduction="mean"), expected_mean, atol=1e-5, rtol=1e-5)


def test_flow_sde_mean_tends_to_euler_as_noise_level_vanishes():
    generator = torch.Generator().manual_seed(0)
    x, v = torch.randn(32, 2, generator=generator), torch.randn(32, 2, generator=generator)
    t, t_next = torch.full((32,), 0.6), torch.full((32,), 0.5)
    euler, _ = EulerODE().moments(x, t, t_next, v)
    gaps = []
    for a in (1.0, 0.1, 0.01, 0.001):
        mean, std = FlowSDE(a).moments(x, t, t_next, v)
        gaps.append((mean - euler).abs().max().item())
        # std = a sqrt(t / (1 - t)) sqrt(-dt), closed form
        torch.testing.assert_close(std.squeeze(-1), torch.full((32,), a * math.sqrt(0.6 / 0.4) * math.sqrt(0.1)))
    assert all(later < earlier / 50 for earlier, later in zip(gaps, gaps[1:])), gaps  # O(a^2)
    assert gaps[-1] < 1e-6


def test_flow_sde_first_step_uses_next_grid_point():
    mean, std = FlowSDE(0.7).moments(torch.zeros(1, 2), torch.tensor([1.0]), torch.tensor([0.9]), torch.ones(1, 2))
    torch.testing.assert_close(std.squeeze(), torch.tensor(0.7 * math.sqrt(1.0 / 0.1) * math.sqrt(0.1)))
    assert torch.isfinite(mean).all()


@pytest.mark.parametrize("name", KERNELS)
def test_sampled_step_matches_its_mean_and_variance(name):
    """10^5 draws of the first step from one fixed state: mean within 5 standard errors."""
    sampler = _sampler(name, num_steps=4)
    n = 100_000
    start = torch.tensor([[0.3, -0.5]]).expand(n, 2).contiguous()
    _, transitions = sampler.sample(batch_size=n, noise=start, generator=torch.Generator().manual_seed(3))
    first = transitions[:, 0]
    mean, std = sampler.transition_moments(first[:1])
    samples = first["x_next"]
    standard_error = std[0] / math.sqrt(n)
    assert ((samples.mean(0) - mean[0]).abs() < 5 * standard_error).all()
    # Sample variance: relative standard error sqrt(2 / n) ~ 0.0045; allow 5 of them.
    relative = samples.var(0) / std[0] ** 2 - 1
    assert (relative.abs() < 5 * math.sqrt(2 / n)).all(), relative


@settings(deadline=None, max_examples=40, derandomize=True)
@given(st.floats(-1e3, 1e3), st.floats(0.0, 1.0), st.integers(0, 1000))
def test_flow_noise_std_stays_inside_its_bounds(scale, t, seed):
    torch.manual_seed(seed)
    kernel = FlowNoise(NoiseHead((3,), hidden=8), sigma_min=0.02, sigma_max=0.3)
    x = scale * torch.randn(16, 3)
    _, std = kernel.moments(x, torch.full((16,), t), torch.full((16,), t - 0.1), torch.zeros(16, 3))
    assert ((std >= 0.02 * (1 - 1e-6)) & (std <= 0.3 * (1 + 1e-6))).all()


@pytest.mark.parametrize("name", ["flow_sde", "flow_noise"])
def test_reference_kl_of_the_loss_matches_the_closed_form(name):
    sampler = _sampler(name)
    reference = copy.deepcopy(sampler)
    with torch.no_grad():
        for p in sampler.parameters():
            p.add_(0.2 * torch.randn_like(p))
    td = next(iter(IndependentGroupCollector(sampler, lambda x: x[..., 0], groups_per_batch=3, group_size=4,
                                             generator=torch.Generator().manual_seed(4))))
    out = TrajectoryMatchingLoss(sampler, reference_actor=reference, kl_to_ref_coeff=1.0)(td)
    transitions = td["transitions"]
    mean, std = sampler.transition_moments(transitions)
    ref_mean, ref_std = reference.transition_moments(transitions)
    if name == "flow_sde":  # equal stds: |mu - mu_ref|^2 / (2 std^2)
        torch.testing.assert_close(std, ref_std)
        expected = ((mean - ref_mean) ** 2 / (2 * std**2)).sum(-1).mean()
    else:
        expected = torch.distributions.kl_divergence(
            torch.distributions.Normal(mean, std), torch.distributions.Normal(ref_mean, ref_std)
        ).sum(-1).mean()
    torch.testing.assert_close(out["kl_to_ref"], expected.detach(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", KERNELS)
def test_gradient_reaches_the_velocity_net_through_log_prob(name):
    sampler = _sampler(name)
    td = next(iter(IndependentGroupCollector(sampler, lambda x: -x.norm(dim=-1), groups_per_batch=2, group_size=6,
                                             generator=torch.Generator().manual_seed(5))))
    TrajectoryMatchingLoss(sampler, beta=1.0)(td)["loss_tm"].backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in sampler.velocity_net.parameters())


def test_sampling_is_deterministic_under_a_generator():
    sampler = _sampler("flow_sde")
    first = sampler.sample(batch_size=8, generator=torch.Generator().manual_seed(7))
    second = sampler.sample(batch_size=8, generator=torch.Generator().manual_seed(7))
    assert torch.equal(first[0], second[0]) and (first[1] == second[1]).all()


def test_conditional_sampling_records_the_condition_and_regroups():
    torch.manual_seed(0)
    sampler = FlowSampler(MLPVelocity(2, hidden=16, cond_dim=3), FlowSDE(0.5), event_shape=(2,), num_steps=3)
    cond = torch.randn(4, 3)
    td = next(iter(IndependentGroupCollector(sampler, lambda x: x[..., 1], group_size=5, contexts=cond)))
    assert td["transitions"].batch_size == (4, 15)
    # Every transition of group g carries context g.
    torch.testing.assert_close(td["transitions", "cond"], cond.unsqueeze(1).expand(4, 15, 3))
    assert torch.equal(sampler.log_prob(td["transitions"]), td["transitions", "log_prob"])


def test_only_listed_steps_are_stochastic():
    sampler = FlowSampler(MLPVelocity(2, hidden=16), FlowSDE(0.7), event_shape=(2,), num_steps=6,
                          stochastic_steps=[1, 4])
    _, transitions = sampler.sample(batch_size=3)
    assert transitions.batch_size == (3, 2) and transitions["step"][0].tolist() == [1, 4]
    torch.testing.assert_close(transitions["t"][0], sampler.times[[1, 4]])


def test_time_grids():
    shifted = time_grid(10, "shifted", shift=3.0)
    assert shifted[0] == 1 and shifted[-1] == 0 and (shifted[1:] < shifted[:-1]).all()
    assert (shifted[1:-1] > time_grid(10)[1:-1]).all()  # more time spent at high noise


def test_bad_configurations_raise():
    with pytest.raises(ValueError, match="kernel must be stochastic"):
        FlowSampler(MLPVelocity(2), EulerODE(), event_shape=(2,))
    with pytest.raises(ValueError, match="solver must be deterministic"):
        FlowSampler(MLPVelocity(2), FlowSDE(), solver=FlowSDE(), event_shape=(2,))
    sampler = FlowSampler(MLPVelocity(2), DDIM(1.0), solver=DDIM(0.0), event_shape=(2,), num_steps=3)
    with pytest.raises(ValueError, match=r"step 2 .* zero std"):
        sampler.sample(batch_size=2)
    with pytest.raises(ValueError, match=r"noise has shape \(2, 3\), expected \(2, 2\)"):
        sampler.sample(batch_size=2, noise=torch.zeros(2, 3))


def test_gaussian_log_prob_rejects_unknown_reduction():
    with pytest.raises(ValueError, match=r"reduction must be one of \('sum', 'mean'\), got 'max'\."):
        gaussian_log_prob(torch.zeros(1, 2), torch.zeros(1, 2), torch.ones(()), 1, "max")


def _toy(name, **kwargs):
    from torchrl_tmpo.toys import GaussianStepActor, HistogramPolicy

    return (GaussianStepActor if name == "gaussian" else HistogramPolicy)(**kwargs)


@pytest.mark.parametrize("build, error, message", [
    (lambda: FlowSDE(0.0), ValueError, r"noise_level must be a finite number > 0, got 0.0\."),
    (lambda: FlowSDE("0.7"), TypeError, r"noise_level must be a real number, got '0.7' \(str\)\."),
    (lambda: FlowNoise(NoiseHead((2,)), sigma_min=0.0), ValueError, r"sigma_min must be a finite number > 0, got 0.0\."),
    (lambda: FlowNoise(NoiseHead((2,)), 0.5, 0.1), ValueError, r"FlowNoise needs sigma_min < sigma_max, got 0.5, 0.1\."),
    (lambda: time_grid(4, "cosine"), ValueError, r"grid must be one of \('uniform', 'shifted'\), got 'cosine'\."),
    (lambda: FlowSampler(MLPVelocity(2), FlowSDE(), event_shape=(2,), grid="cosine"), ValueError,
     r"grid must be one of \('uniform', 'shifted'\), got 'cosine'\."),
    (lambda: _toy("gaussian", reduction="max"), ValueError, r"reduction must be one of \('sum', 'mean'\), got 'max'\."),
    (lambda: _toy("gaussian", event_dim=0), ValueError, r"event_dim must be an integer >= 1, got 0\."),
    (lambda: _toy("gaussian", std=0.0), ValueError, r"std must be a finite number > 0, got 0.0\."),
    (lambda: _toy("histogram", num_bins=2.0), TypeError, r"num_bins must be an integer, got 2.0 \(float\)\."),
    (lambda: _toy("histogram", reduction="max"), ValueError, r"reduction must be one of \('sum', 'mean'\), got 'max'\."),
    (lambda: _toy("histogram", high=float("nan")), ValueError, r"high must be a finite number, got nan\."),
])
def test_kernel_grid_and_toy_arguments_are_checked_with_one_wording(build, error, message):
    with pytest.raises(error, match=message):
        build()


def test_flow_matching_bc_recovers_both_modes_of_a_two_mode_data_set():
    torch.manual_seed(0)
    centers = torch.tensor([[-1.0, 0.0], [1.0, 0.0]])
    net = MLPVelocity(2, hidden=64)
    loss = FlowMatchingBCLoss(net)
    optimizer = torch.optim.Adam(net.parameters(), lr=5e-3)
    for _ in range(1000):
        data = centers[torch.randint(0, 2, (256,))] + 0.1 * torch.randn(256, 2)
        out = loss(TensorDict({"x": data}, [256]))
        optimizer.zero_grad()
        out["loss_bc"].backward()
        optimizer.step()
    # Deterministic ODE sampling (no stochastic steps) from fresh noise.
    sampler = FlowSampler(net, FlowSDE(0.7), event_shape=(2,), num_steps=20, stochastic_steps=[])
    samples, _ = sampler.sample(batch_size=2000, generator=torch.Generator().manual_seed(1))
    near = (samples.unsqueeze(1) - centers).norm(dim=-1) < 0.3
    share = near.float().mean(0)
    assert (share > 0.35).all(), share
    assert share.sum() > 0.85, share


# --------------------------------------------------------------------------- recorded == recomputed
# Every kernel x velocity net the library ships: the log-density FlowSampler records while sampling
# and the one log_prob recomputes go through the same function on the same rows (one recorded step
# at a time), so they are equal bit for bit. B = 6 on purpose: MKL rounds the last rows of a
# 6-row product apart from the same rows of a longer one, which a single [B * n]-row evaluation hit.
_B = 6


def _tiny_sd3():
    diffusers = pytest.importorskip("diffusers")
    return diffusers.SD3Transformer2DModel(
        sample_size=4, patch_size=2, in_channels=1, num_layers=1, attention_head_dim=8, num_attention_heads=2,
        joint_attention_dim=16, caption_projection_dim=16, pooled_projection_dim=8, out_channels=1,
        pos_embed_max_size=4)


def _tiny_flux():
    diffusers = pytest.importorskip("diffusers")
    return diffusers.FluxTransformer2DModel(
        patch_size=1, in_channels=4, num_layers=1, num_single_layers=1, attention_head_dim=8,
        num_attention_heads=2, joint_attention_dim=16, pooled_projection_dim=8, axes_dims_rope=(2, 2, 4))


def _diffusers_net(transformer):
    from torchrl_tmpo.modules import ClassPromptEmbedding, DiffusersVelocity

    return DiffusersVelocity(transformer, cond_encoder=ClassPromptEmbedding.for_transformer(transformer, 3))


def _velocity_net(name):
    """(net, event_shape, condition of batch [_B]), random init (no download)."""
    from torchrl_tmpo.modules import ChunkVelocity, ClassConditionalMLPVelocity

    torch.manual_seed(0)
    labels = torch.arange(_B) % 3
    if name == "mlp":
        return MLPVelocity(4, hidden=32, cond_dim=3), (4,), torch.randn(_B, 3)
    if name == "chunk":
        observation = TensorDict({"observation": torch.randn(_B, 5)}, [_B])
        return ChunkVelocity(horizon=3, action_dim=2, observation_dim=5, hidden=32), (3, 2), observation
    if name == "class_mlp":
        return ClassConditionalMLPVelocity((1, 4, 4), num_classes=3, hidden=32), (1, 4, 4), labels
    if name == "sd3":
        return _diffusers_net(_tiny_sd3()), (1, 4, 4), labels
    return _diffusers_net(_tiny_flux()), (1, 4, 4), labels


VELOCITY_NETS = ["mlp", "chunk", "class_mlp", "sd3", "flux"]


def _exact_sampler(kernel, net, dtype=torch.float32, num_steps=5):
    velocity_net, event_shape, cond = _velocity_net(net)
    torch.manual_seed(1)
    if kernel == "flow_sde":
        transition, steps = FlowSDE(0.7), None
    elif kernel == "flow_noise":
        transition, steps = FlowNoise(NoiseHead(event_shape, hidden=16)), None
    else:  # DDIM's last step (to alpha_bar = 1) has zero variance
        transition, steps = DDIM(eta=1.0), list(range(num_steps - 1))
    sampler = FlowSampler(velocity_net, transition, event_shape=event_shape, num_steps=num_steps,
                          stochastic_steps=steps).to(dtype)
    if isinstance(cond, TensorDict) or cond.is_floating_point():
        cond = cond.to(dtype)
    return sampler, cond


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("net", VELOCITY_NETS)
@pytest.mark.parametrize("kernel", KERNELS)
def test_recorded_and_recomputed_log_prob_are_bitwise_equal(kernel, net, dtype):
    sampler, cond = _exact_sampler(kernel, net, dtype)
    _, transitions = sampler.sample(cond, generator=torch.Generator().manual_seed(0))
    recorded = transitions["log_prob"]
    with torch.no_grad():
        assert torch.equal(sampler.log_prob(transitions), recorded)
        # A reshape, a transpose and an interleaving of the steps that keeps each step's rows in order.
        assert torch.equal(sampler.log_prob(transitions.reshape(2, -1)), recorded.reshape(2, -1))
        transposed = transitions.transpose(0, 1).contiguous()
        assert torch.equal(sampler.log_prob(transposed), recorded.transpose(0, 1))
        flat = transitions.reshape(-1)
        steps = flat["step"]
        slots = steps[torch.randperm(steps.shape[0], generator=torch.Generator().manual_seed(2))]
        interleaved = torch.empty_like(steps)
        for k in sampler.stochastic_steps:  # the slots of step k take its rows, in their order
            interleaved[slots == k] = (steps == k).nonzero().squeeze(1)
        assert torch.equal(sampler.log_prob(flat[interleaved]), recorded.reshape(-1)[interleaved])


@pytest.mark.parametrize("kernel", KERNELS)
def test_action_chunk_policy_and_group_collector_layouts_rescore_bitwise(kernel):
    from torchrl_tmpo.modules import ActionChunkPolicy

    sampler, cond = _exact_sampler(kernel, "chunk")
    policy = ActionChunkPolicy(sampler, execute_horizon=2, generator=torch.Generator().manual_seed(0))
    td = policy(TensorDict({"observation": cond["observation"].reshape(2, 3, 5)}, [2, 3]))
    with torch.no_grad():
        assert torch.equal(policy.log_prob(td["chunk_transitions"]), td["chunk_transitions", "log_prob"])
    # The collector's [G, K * n] layout (G * K = 6 rows per step).
    sampler, _ = _exact_sampler(kernel, "mlp")
    batch = next(iter(IndependentGroupCollector(sampler, lambda x: x[..., 0], group_size=3,
                                                contexts=torch.randn(2, 3), seed=0)))
    with torch.no_grad():
        assert torch.equal(sampler.log_prob(batch["transitions"]), batch["transitions", "log_prob"])


def test_transition_moments_are_the_moments_sampling_used():
    sampler, cond = _exact_sampler("flow_noise", "mlp")
    _, transitions = sampler.sample(cond, generator=torch.Generator().manual_seed(0))
    mean, std = sampler.transition_moments(transitions)
    assert mean.shape == std.shape == transitions["x"].shape
    recomputed = gaussian_log_prob(transitions["x_next"], mean, std, 1)
    torch.testing.assert_close(recomputed, transitions["log_prob"], atol=1e-5, rtol=0)
    recomputed.sum().backward()
    assert all(p.grad is not None for p in sampler.velocity_net.parameters())


@pytest.mark.parametrize("kernel", KERNELS)
def test_rows_without_a_shared_step_are_rescored_with_per_row_times(kernel):
    sampler, cond = _exact_sampler(kernel, "mlp")
    _, transitions = sampler.sample(cond, generator=torch.Generator().manual_seed(0))
    recorded = transitions["log_prob"]
    without_step = transitions.exclude("step")
    foreign_step = transitions.clone().set("step", torch.full_like(transitions["step"], 99))
    with torch.no_grad():
        for variant in (without_step, foreign_step):
            torch.testing.assert_close(sampler.log_prob(variant), recorded, atol=5e-4, rtol=0)
        # Times that differ within a step: that step is scored per row, in the right order; the
        # other steps still share their times and rescore bit for bit.
        shifted = transitions.clone()
        shifted["t"][0, 0] = shifted["t"][0, 0] - 0.05
        lp = sampler.log_prob(shifted)
        assert torch.equal(lp[:, 1:], recorded[:, 1:])
        torch.testing.assert_close(lp[1:, 0], recorded[1:, 0], atol=5e-4, rtol=0)
        assert (lp[0, 0] - recorded[0, 0]).abs() > 1e-3


# Rows rescored in other batches than sampling drew (a loss's micro_batch chunks) agree only to
# rounding; the bounds FlowSampler.log_prob documents, measured on these nets at random init.
_CHUNKED_FLOAT32_BOUND = {"flow_sde": 2e-5, "flow_noise": 2e-5, "ddim": 1e-3}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("net", ["mlp", "chunk", "class_mlp"])
@pytest.mark.parametrize("kernel", KERNELS)
def test_chunked_rescoring_differs_by_rounding_only(kernel, net, dtype):
    sampler, cond = _exact_sampler(kernel, net, dtype)
    _, transitions = sampler.sample(cond, generator=torch.Generator().manual_seed(0))
    flat = transitions.reshape(-1)
    with torch.no_grad():
        for chunk in (1, 4, 7):
            chunked = torch.cat([sampler.log_prob(flat[i:i + chunk]) for i in range(0, flat.shape[0], chunk)])
            ratio = torch.exp(chunked - flat["log_prob"])
            if dtype == torch.float64:  # the ratio moves by less than 1e-6 (in fact ~1e-13)
                assert (ratio - 1).abs().max() <= 1e-6
            else:
                assert (chunked - flat["log_prob"]).abs().max() <= _CHUNKED_FLOAT32_BOUND[kernel]


@pytest.mark.parametrize("kernel", KERNELS)
def test_losses_see_an_on_policy_ratio_of_exactly_one(kernel):
    from torchrl_tmpo import FlowGRPOLoss

    sampler, _ = _exact_sampler(kernel, "mlp")
    batch = next(iter(IndependentGroupCollector(sampler, lambda x: x[..., 0], group_size=3,
                                                contexts=torch.randn(2, 3), seed=0)))
    out = FlowGRPOLoss(sampler, clip_epsilon=0.2)(batch)
    assert out["ratio_mean"].item() == 1.0 and out["kl_approx"].item() == 0.0
    assert out["clip_fraction"].item() == 0.0
    # The anchored target scores each path by log pi - log pi_old: exactly 0 on-policy.
    out = TrajectoryMatchingLoss(sampler, beta=1.0, target="anchored", reference_actor=copy.deepcopy(sampler))(batch)
    assert out["score_std"].item() == 0.0
