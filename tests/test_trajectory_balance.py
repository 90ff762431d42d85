"""TrajectoryBalanceLoss and replay training against independent truth: the REINFORCE gradient identity
(autograd on hand-built path scores), the closed-form fixed point pi_ref exp(beta R) / Z reached off-policy
(exact histogram masses), the closed-form log-partition, and the KL budget's reward-scale invariance."""

import copy
import math

import pytest
import torch
from tensordict import TensorDict

import torchrl_tmpo
from torchrl_tmpo.collectors import IndependentGroupCollector
from torchrl_tmpo.objectives import TrajectoryBalanceLoss
from torchrl_tmpo.objectives.trajectory_matching import BUDGET_DIAGNOSTICS
from torchrl_tmpo.toys import GaussianStepActor, HistogramPolicy
from torchrl_tmpo.trainers import group_replay_buffer, load_checkpoint, replay_train_step, save_checkpoint
from conftest import perturbed_copy  # noqa: E402

# ---------------------------------------------------------------------------------------------- helpers


def _hand_scores(actor, batch):
    """Path scores built by hand: ``sum_l w[i, l] * log_prob[index[i, l]]`` (no library scoring)."""
    log_prob = actor.log_prob(batch["transitions"])
    index, weight = batch["trajectories", "path_index"], batch["trajectories", "path_weight"]
    return (log_prob.gather(-1, index.flatten(-2)).view_as(index) * weight).sum(-1)


def _gaussian_batch(actor, reward, num_groups=4, group_size=6, seed=0):
    generator = torch.Generator().manual_seed(seed)
    starts = torch.randn(num_groups, actor.event_dim, generator=generator, dtype=torch.float64)
    collector = IndependentGroupCollector(actor, reward, num_groups, group_size, contexts=starts,
                                          generator=generator, sample_kwargs={"num_steps": 3})
    return next(iter(collector))


def _flat_grad(values, parameters):
    return torch.cat([g.flatten() for g in torch.autograd.grad(values, parameters, allow_unused=False)])


def _relative_error(value, expected):
    return ((value - expected).norm() / expected.norm()).item()


def _bin_masses(policy):
    """Exact bin masses of a HistogramPolicy, from its interval masses (float64)."""
    edges = [policy.low + policy.width * b for b in range(policy.num_bins + 1)]
    return torch.stack([policy.interval_mass(lo, hi).double() for lo, hi in zip(edges[:-1], edges[1:])])


def _total_variation(p, q):
    return 0.5 * (p - q).abs().sum().item()


NUM_BINS, BETA = 10, 2.0


def _histogram_problem(seed=0):
    """Reference (non-uniform), a piecewise-constant reward per bin and the closed-form target."""
    generator = torch.Generator().manual_seed(seed)
    reference = HistogramPolicy(num_bins=NUM_BINS, low=0.0, high=1.0)
    with torch.no_grad():
        reference.logits.copy_(0.8 * torch.randn(NUM_BINS, generator=generator))
    bin_reward = torch.rand(NUM_BINS, generator=generator)

    def reward(x):
        return bin_reward[reference._bin_of(x[..., 0])]

    p_ref = torch.softmax(reference.logits.double(), -1)
    tilted = p_ref * torch.exp(BETA * bin_reward.double())
    return reference, reward, tilted / tilted.sum(), math.log(tilted.sum().item())


def _behaviour(seed=1):
    """A fixed histogram, different from the reference and the target, covering every bin."""
    behaviour = HistogramPolicy(num_bins=NUM_BINS, low=0.0, high=1.0)
    with torch.no_grad():
        behaviour.logits.copy_(0.5 * torch.randn(NUM_BINS, generator=torch.Generator().manual_seed(seed)))
    return behaviour.requires_grad_(False)


def _without_recorded_log_prob(batch):
    """Drops the behaviour's recorded log-densities: a loss that read them would raise."""
    batch.set("transitions", batch["transitions"].exclude("log_prob", "log_prob_reduction"))
    return batch


# ---------------------------------------------------------------------------------------------- gradient identity


@pytest.mark.parametrize("reward_name", ["linear", "constant"])
@pytest.mark.parametrize(("beta", "micro_batch"), [(0.75, None), (0.75, 5), (3.0, 7)])  # exact in float32
def test_the_gradient_is_minus_twice_reinforce_with_a_group_mean_baseline(beta, micro_batch, reward_name):
    """grad L = -(2/K) sum_i (A_i - mean A) grad s_theta,i averaged over groups, A = beta R - (s - s_ref):
    exact per batch in float64. A constant reward (every group uninformative) still trains."""
    torch.manual_seed(0)
    actor = GaussianStepActor(event_dim=3, hidden=16).double()
    reference = perturbed_copy(actor, scale=0.2)
    reward = (lambda x: x[..., 0] + 0.5 * x[..., 1] ** 2) if reward_name == "linear" else (lambda x: 0 * x[..., 0])
    batch = _gaussian_batch(actor, reward)
    parameters = list(actor.parameters())

    loss = TrajectoryBalanceLoss(actor, reference, beta=beta, micro_batch=micro_batch)
    out = loss(batch)
    gradient = _flat_grad(out["loss_trajectory_balance"], parameters)

    scores = _hand_scores(actor, batch)
    with torch.no_grad():
        advantage = beta * batch["trajectories", "episode_reward"] - (scores - _hand_scores(reference, batch))
    group_size = scores.shape[-1]
    reinforce = (-(2 / group_size) * ((advantage - advantage.mean(-1, keepdim=True)) * scores).sum(-1)).mean()
    expected = _flat_grad(reinforce, parameters)
    assert expected.norm() > 0
    assert _relative_error(gradient, expected) <= 1e-10
    # The value: the mean over all groups of the within-group variance of d = -A.
    torch.testing.assert_close(out["loss_trajectory_balance"].detach(),
                               advantage.var(-1, correction=0).mean(), rtol=1e-12, atol=0)
    torch.testing.assert_close(out["residual_std"], advantage.std(-1, correction=0).mean(), rtol=1e-12, atol=0)
    torch.testing.assert_close(out["log_partition"], advantage.mean(), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("micro_batch", [None, 5])
def test_the_learned_log_partition_gradient_per_context(micro_batch):
    """L = mean_i (log Z[c] + d_i)^2: grad_theta = -(2/GK) sum (A_i - log Z[c]) grad s_i and
    grad log Z[c] = (2/GK) sum over c's trajectories of (log Z[c] - A_i); with micro_batch too."""
    torch.manual_seed(1)
    actor = GaussianStepActor(event_dim=3, hidden=16).double()
    reference = perturbed_copy(actor, scale=0.2)
    batch = _gaussian_batch(actor, lambda x: x[..., 0], num_groups=5)
    context = torch.tensor([2, 0, 2, 1, 0])
    batch.set("prompt", context)
    loss = TrajectoryBalanceLoss(actor, reference, beta=1.25, log_partition="learned", num_contexts=3,
                                 micro_batch=micro_batch).double()
    loss.set_keys(context_index="prompt")
    with torch.no_grad():
        loss.log_partition.copy_(torch.tensor([0.4, -0.3, 1.1]))
    assert any(p is loss.log_partition for p in loss.parameters())
    parameters = [*actor.parameters(), loss.log_partition]
    out = loss(batch)
    gradient = _flat_grad(out["loss_trajectory_balance"], parameters)

    scores = _hand_scores(actor, batch)
    with torch.no_grad():
        advantage = 1.25 * batch["trajectories", "episode_reward"] - (scores - _hand_scores(reference, batch))
    log_z = loss.log_partition.detach()[context].unsqueeze(-1)
    count = scores.numel()
    surrogate = -(2 / count) * ((advantage - log_z) * scores).sum()
    expected_theta = _flat_grad(surrogate, list(actor.parameters()))
    expected_log_z = torch.zeros(3, dtype=torch.float64).index_add_(
        0, context, (2 / count) * (log_z - advantage).sum(-1))
    expected = torch.cat([expected_theta, expected_log_z])
    assert _relative_error(gradient, expected) <= 1e-10
    torch.testing.assert_close(out["loss_trajectory_balance"].detach(), (log_z - advantage).square().mean(),
                               rtol=1e-12, atol=0)


# ---------------------------------------------------------------------------------------------- off-policy fixed point


def _train_histogram(loss, batches, steps, lr=0.05):
    optimizer = torch.optim.Adam(loss.parameters(), lr=lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1 - step / steps)
    for _, batch in zip(range(steps), batches):
        out = loss(batch)
        optimizer.zero_grad()
        out["loss_trajectory_balance"].backward()
        optimizer.step()
        scheduler.step()
    return out


@pytest.mark.parametrize("log_partition", ["group_mean", "learned"])
def test_training_only_on_another_policys_samples_reaches_pi_ref_exp_beta_r(log_partition):
    """From a fixed behaviour histogram (recorded log-densities dropped: no importance weights), the
    policy reaches p_ref exp(beta R) / Z in total variation, and a learned log Z reaches log E_ref[exp(beta R)]."""
    reference, reward, target, log_z = _histogram_problem()
    actor = copy.deepcopy(reference).requires_grad_(True)
    initial_tv = _total_variation(_bin_masses(actor), target)
    collector = IndependentGroupCollector(_behaviour(), reward, groups_per_batch=16, group_size=8,
                                          total_groups=16 * 200, seed=3)
    loss = TrajectoryBalanceLoss(actor, reference, beta=BETA, log_partition=log_partition)
    _train_histogram(loss, (_without_recorded_log_prob(batch) for batch in collector), steps=200)
    assert initial_tv > 0.1
    assert _total_variation(_bin_masses(actor), target) < 0.02
    if log_partition == "learned":
        assert loss.log_partition.item() == pytest.approx(log_z, abs=0.01)


def test_with_a_smooth_reward_the_fixed_point_is_the_bin_average_tilt():
    """A smooth reward: the least-squares fixed point tilts each bin by beta times the behaviour's mean reward
    in it (its exact bin average: the behaviour is uniform within a bin)."""
    reference, _, _, _ = _histogram_problem()
    actor = copy.deepcopy(reference).requires_grad_(True)

    def reward(x):
        return torch.sin(4 * x[..., 0])

    edges = torch.linspace(0, 1, NUM_BINS + 1, dtype=torch.float64)
    bin_average = (torch.cos(4 * edges[:-1]) - torch.cos(4 * edges[1:])) / (4 * (edges[1:] - edges[:-1]))
    tilted = torch.softmax(reference.logits.double(), -1) * torch.exp(BETA * bin_average)
    collector = IndependentGroupCollector(_behaviour(), reward, groups_per_batch=32, group_size=16,
                                          total_groups=32 * 200, seed=4)
    loss = TrajectoryBalanceLoss(actor, reference, beta=BETA)
    assert _total_variation(_bin_masses(actor), tilted / tilted.sum()) > 0.1
    _train_histogram(loss, iter(collector), steps=200)
    assert _total_variation(_bin_masses(actor), tilted / tilted.sum()) < 0.02


def test_a_learned_log_partition_per_context_converges_to_its_group_mean_estimate():
    """With the policy fixed, each context's log Z reaches the mean of -d over that context's trajectories
    (the least-squares optimum), where the gradient in log Z vanishes."""
    torch.manual_seed(2)
    actor = GaussianStepActor(event_dim=2, hidden=8).double().requires_grad_(False)
    reference = perturbed_copy(actor, scale=0.2)
    batch = _gaussian_batch(actor, lambda x: 3 * x[..., 0], num_groups=6)
    context = torch.tensor([0, 1, 2, 0, 2, 2])
    batch.set("context_index", context)
    loss = TrajectoryBalanceLoss(actor, reference, beta=0.8, log_partition="learned", num_contexts=3).double()
    optimizer = torch.optim.LBFGS([loss.log_partition], lr=1.0, max_iter=50, line_search_fn="strong_wolfe",
                                  tolerance_grad=1e-12, tolerance_change=1e-15)

    def closure():
        optimizer.zero_grad()
        value = loss(batch)["loss_trajectory_balance"]
        value.backward()
        return value

    optimizer.step(closure)
    with torch.no_grad():
        minus_d = 0.8 * batch["trajectories", "episode_reward"] - (_hand_scores(actor, batch)
                                                                   - _hand_scores(reference, batch))
    expected = torch.stack([minus_d[context == c].mean() for c in range(3)])
    torch.testing.assert_close(loss.log_partition.detach(), expected, atol=1e-6, rtol=0)
    assert loss.log_partition.grad.abs().max() < 1e-6


# ---------------------------------------------------------------------------------------------- replay


class _CountingHistogram(HistogramPolicy):
    """Counts the samples its log_prob scores (to see what the reference rescores)."""

    scored = 0

    def log_prob(self, transitions, *, reduction="sum"):
        type(self).scored += transitions.numel()
        return super().log_prob(transitions, reduction=reduction)


def test_replay_training_on_groups_of_older_policies_reaches_the_same_fixed_point():
    """Batches collected by the policy as it trains, each step on the fresh groups plus replayed ones; the
    reference scores the fresh groups only (the stored groups carry their cached reference log-densities)."""
    base, reward, target, _ = _histogram_problem()
    reference = _CountingHistogram(num_bins=NUM_BINS, low=0.0, high=1.0)
    reference.load_state_dict(base.state_dict())
    actor = HistogramPolicy(num_bins=NUM_BINS, low=0.0, high=1.0)
    actor.load_state_dict(base.state_dict())
    loss = TrajectoryBalanceLoss(actor, reference, beta=BETA)
    optimizer = torch.optim.Adam(loss.parameters(), lr=0.05)
    buffer = group_replay_buffer(capacity=256, groups_per_sample=24, seed=0)
    steps, groups, size = 150, 8, 8
    collector = IndependentGroupCollector(actor, reward, groups_per_batch=groups, group_size=size,
                                          total_groups=groups * steps, seed=5)
    _CountingHistogram.scored = 0
    replayed = [int(replay_train_step(loss, optimizer, batch, buffer)["replayed_groups"]) for batch in collector]
    assert replayed == [0] + [24] * (steps - 1) and len(buffer) == 256
    assert _CountingHistogram.scored == steps * groups * size  # each fresh sample once, never a replayed one
    assert _total_variation(_bin_masses(actor), target) < 0.02


def test_a_replay_step_is_a_train_step_on_the_fresh_and_the_replayed_groups():
    """The same gradient as the loss on [fresh, replayed] concatenated, with the buffer's draws reproducible
    from its seed and resumable from a weights-only checkpoint."""
    reference, reward, _, _ = _histogram_problem()
    collector = IndependentGroupCollector(_behaviour(), reward, groups_per_batch=4, group_size=5, total_groups=12,
                                          seed=6)
    first, second, third = list(collector)
    buffer = group_replay_buffer(capacity=16, groups_per_sample=6, seed=11)
    actor = copy.deepcopy(reference).requires_grad_(True)
    with torch.no_grad():
        actor.logits.add_(0.3)  # some non-zero gradient
        actor.logits[0] -= 1.0
    loss = TrajectoryBalanceLoss(actor, reference, beta=BETA)
    optimizer = torch.optim.SGD(loss.parameters(), lr=0.0)  # steps, but keeps the parameters
    replay_train_step(loss, optimizer, first, buffer)
    replay_train_step(loss, optimizer, second, buffer)
    state = buffer.state_dict()

    twin = group_replay_buffer(capacity=16, groups_per_sample=6, seed=99)
    path = __import__("tempfile").mkdtemp() + "/replay.pt"
    save_checkpoint({"replay": state}, path)
    twin.load_state_dict(load_checkpoint(path)["replay"])
    expected_groups = twin.sample()
    out = replay_train_step(loss, optimizer, third, buffer)
    gradient = actor.logits.grad.clone()

    combined = torch.cat([third, expected_groups], 0)
    actor.zero_grad()
    expected = loss(combined)["loss_trajectory_balance"]
    expected.backward()
    torch.testing.assert_close(out["loss_trajectory_balance"], expected.detach(), rtol=0, atol=0)
    torch.testing.assert_close(gradient, actor.logits.grad, rtol=0, atol=0)
    assert gradient.norm() > 0
    # The replayed groups are past ones: rewards of the first two batches only.
    past = torch.cat([first["trajectories", "episode_reward"], second["trajectories", "episode_reward"]])
    assert all((row == past).all(-1).any() for row in expected_groups["trajectories", "episode_reward"])


def test_a_batch_of_another_layout_is_refused_naming_the_entry_and_both_shapes():
    reference, reward, _, _ = _histogram_problem()
    loss = TrajectoryBalanceLoss(copy.deepcopy(reference).requires_grad_(True), reference)
    optimizer = torch.optim.SGD(loss.parameters(), lr=0.1)
    buffer = group_replay_buffer(capacity=8, groups_per_sample=2, seed=0)

    def batch(group_size):
        return next(iter(IndependentGroupCollector(_behaviour(), reward, groups_per_batch=2, group_size=group_size,
                                                   seed=0)))

    replay_train_step(loss, optimizer, batch(4), buffer)
    shapes = r"per-group shape \(6, 1\) \(torch.float32\), but the replay buffer stores \(4, 1\)"
    with pytest.raises(ValueError, match=shapes):
        replay_train_step(loss, optimizer, batch(6), buffer)
    assert len(buffer) == 2  # refused before extending
    with pytest.raises(ValueError, match=r"batch \[G\].*got batch \(\)"):
        replay_train_step(loss, optimizer, batch(4)[0], buffer)


def test_the_replay_buffer_arguments_are_checked():
    with pytest.raises(ValueError, match="capacity must be an integer >= 1, got 0"):
        group_replay_buffer(0, 2)
    with pytest.raises(ValueError, match="give seed or generator, not both"):
        group_replay_buffer(4, 2, seed=0, generator=torch.Generator())
    # Two buffers of one seed draw the same groups.
    draws = []
    for _ in range(2):
        buffer = group_replay_buffer(8, 3, seed=7)
        buffer.extend(TensorDict({"r": torch.arange(8.0)}, [8]))
        draws.append(torch.stack([buffer.sample()["r"] for _ in range(4)]))
    torch.testing.assert_close(draws[0], draws[1], rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------- KL budget


def _budget_run(reward_scale, updates=20):
    torch.manual_seed(0)
    actor = GaussianStepActor(event_dim=2, hidden=16).double()
    loss = TrajectoryBalanceLoss(actor, perturbed_copy(actor, scale=0.1), kl_budget=0.1)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    collector = IndependentGroupCollector(actor, lambda x: reward_scale * x[..., 0], groups_per_batch=4,
                                          group_size=8, contexts=torch.zeros(4, 2, dtype=torch.float64),
                                          total_groups=4 * updates, generator=torch.Generator().manual_seed(1),
                                          sample_kwargs={"num_steps": 3})
    outputs = []
    for batch in collector:
        out = loss(batch)
        optimizer.zero_grad()
        out["loss_trajectory_balance"].backward()
        optimizer.step()
        outputs.append(out.detach())
    return torch.cat([p.detach().flatten() for p in actor.parameters()]), outputs


def test_the_kl_budget_trains_the_same_whatever_the_reward_scale():
    runs = {scale: _budget_run(scale) for scale in (0.01, 1.0, 100.0)}
    for scale in (0.01, 100.0):
        torch.testing.assert_close(runs[scale][0], runs[1.0][0], atol=1e-5, rtol=0)
    for out in runs[1.0][1]:
        assert set(BUDGET_DIAGNOSTICS) <= set(out.keys())
        assert out["target_kl_to_reference"].item() == pytest.approx(0.1, abs=1e-6)
        assert out["beta_solved"].item() > 0
    for scale in (0.01, 100.0):  # the solved temperature scales inversely with the rewards
        ratio = runs[scale][1][0]["beta_solved"] / runs[1.0][1][0]["beta_solved"]
        assert ratio.item() == pytest.approx(1 / scale, rel=1e-9)


def test_the_kl_budget_reads_the_recorded_log_prob_and_beta_does_not():
    reference, reward, _, _ = _histogram_problem()
    batch = _without_recorded_log_prob(next(iter(IndependentGroupCollector(_behaviour(), reward, 2, 4, seed=0))))
    actor = copy.deepcopy(reference).requires_grad_(True)
    assert torch.isfinite(TrajectoryBalanceLoss(actor, reference)(batch)["loss_trajectory_balance"])
    with pytest.raises(KeyError, match="needs the sampling-time log-density at 'log_prob'"):
        TrajectoryBalanceLoss(actor, reference, kl_budget=0.1)(batch)


# ---------------------------------------------------------------------------------------------- API and bad input


def test_the_api():
    actor = GaussianStepActor(event_dim=2)
    assert torchrl_tmpo.TrajectoryBalanceLoss is TrajectoryBalanceLoss
    loss = TrajectoryBalanceLoss(actor, copy.deepcopy(actor), beta=0.5)
    assert loss.out_keys == ["loss_trajectory_balance", "residual_std", "log_partition", "score_gap"]
    assert {id(p) for p in loss.parameters()} == {id(p) for p in actor.parameters()}  # not the reference's
    loss.beta = 0.25  # schedulable, in place
    assert loss.beta.item() == 0.25 and "beta" in dict(loss.named_buffers())
    budget = TrajectoryBalanceLoss(actor, copy.deepcopy(actor), kl_budget=0.1)
    assert budget.out_keys[4:] == list(BUDGET_DIAGNOSTICS)


def _tb(**kwargs):
    actor = GaussianStepActor(event_dim=2)
    return TrajectoryBalanceLoss(actor, copy.deepcopy(actor), **kwargs)


@pytest.mark.parametrize(("make", "error", "message"), [
    (lambda: TrajectoryBalanceLoss(GaussianStepActor(2)), ValueError, "needs a reference_actor"),
    (lambda: _tb(beta=1.0, kl_budget=0.1), ValueError, "give beta or kl_budget, not both"),
    (lambda: _tb(kl_budget=0.0), ValueError, "kl_budget must be a finite number > 0, got 0.0"),
    (lambda: _tb(beta=-1.0), ValueError, "beta must be a finite number >= 0, got -1.0"),
    (lambda: _tb(log_partition="mean"), ValueError, "log_partition"),
    (lambda: _tb(num_contexts=2), ValueError, "num_contexts=2 needs log_partition='learned'"),
    (lambda: _tb(log_partition="learned", num_contexts=0), ValueError, "num_contexts must be an integer >= 1"),
])
def test_bad_arguments_are_refused_with_a_reason(make, error, message):
    with pytest.raises(error, match=message):
        make()


def _context_batch(index):
    torch.manual_seed(0)
    actor = GaussianStepActor(event_dim=2, hidden=8)
    batch = next(iter(IndependentGroupCollector(actor, lambda x: x[..., 0], 4, 3, contexts=torch.zeros(4, 2),
                                                seed=0)))
    if index is not None:
        if index.shape[:1] != batch.batch_size:  # (a TensorDict of batch [G] refuses it)
            batch.batch_size = torch.Size([])
        batch.set("group_context", index)
    loss = TrajectoryBalanceLoss(actor, copy.deepcopy(actor), log_partition="learned", num_contexts=3)
    loss.set_keys(context_index="group_context")
    return loss, batch


@pytest.mark.parametrize(("index", "error", "message"), [
    (None, KeyError, r"context index at 'group_context' \(\[G\] long, in \[0, 3\)\)"),
    (torch.tensor([0, 1, 2]), ValueError, r"'group_context' has shape \(3,\), expected one per group, \(4,\)"),
    (torch.zeros(4, 1, dtype=torch.long), ValueError, r"'group_context' has shape \(4, 1\)"),
    (torch.tensor([0, 3, 1, 2]), ValueError, r"'group_context' holds 3 at index \(1,\).*\[0, 3\)"),
    (torch.tensor([0, 1, -1, 2]), ValueError, r"'group_context' holds -1 at index \(2,\)"),
    (torch.tensor([0.0, 1.0, 1.0, 2.0]), ValueError, r"'group_context' must be an integer tensor, got torch.float32"),
])
def test_a_bad_context_index_is_refused_naming_the_key(index, error, message):
    loss, batch = _context_batch(index)
    with pytest.raises(error, match=message):
        loss(batch)


def test_a_good_context_index_and_a_scheduled_negative_beta():
    loss, batch = _context_batch(torch.tensor([2, 0, 1, 2]))
    assert torch.isfinite(loss(batch)["loss_trajectory_balance"])
    loss.beta = -1.0
    with pytest.raises(ValueError, match="beta must be a finite number >= 0, got -1.0"):
        loss(batch)


# ---------------------------------------------------------------------------------------------- extremes


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kwargs", [{"beta": 1e6}, {"beta": 1e6, "log_partition": "learned", "micro_batch": 3},
                                    {"kl_budget": 0.5}])
def test_extreme_temperature_and_scores_stay_finite(dtype, kwargs):
    """beta = 1e6 and log-densities of magnitude ~1e3 (logits spread over 2000 nats), rewards up to 1e6."""
    generator = torch.Generator().manual_seed(0)
    actor = HistogramPolicy(num_bins=NUM_BINS, low=0.0, high=1.0).to(dtype)
    reference = HistogramPolicy(num_bins=NUM_BINS, low=0.0, high=1.0).to(dtype)
    with torch.no_grad():
        actor.logits.copy_(1e3 * torch.rand(NUM_BINS, generator=generator) - 500)
        reference.logits.copy_(-1e3 * torch.rand(NUM_BINS, generator=generator) + 500)
    scale = 1.0 if "beta" in kwargs else 1e6
    batch = next(iter(IndependentGroupCollector(_behaviour(), lambda x: scale * x[..., 0].to(dtype), 4, 6, seed=0)))
    loss = TrajectoryBalanceLoss(actor, reference, **kwargs).to(dtype)
    out = loss(batch)
    out["loss_trajectory_balance"].backward()
    assert all(torch.isfinite(value).all() for value in out.values())
    assert out["loss_trajectory_balance"].dtype in (dtype, torch.float64) and out["loss_trajectory_balance"] > 0
    gradients = [p.grad for p in loss.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in gradients)
    assert actor.logits.grad.abs().sum() > 0
