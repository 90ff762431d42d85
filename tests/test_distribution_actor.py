"""DistributionActor against torch.distributions: log-densities, Gaussian moments, KLs, records, errors."""

import pytest
import torch
from conftest import perturbed_copy
from tensordict import TensorDict
from tensordict.nn import (
    NormalParamExtractor,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
)
from torch import distributions as D
from torchrl.modules import MLP, IndependentNormal, ProbabilisticActor, TanhNormal

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.data import LOG_PROB_REDUCTION_CODES, TransitionKeys, independent_groups
from torchrl_tmpo.modules import DistributionActor

OBSERVATION_DIM, ACTION_DIM = 3, 2
DISTRIBUTIONS = {"tanh_normal": TanhNormal, "independent_normal": IndependentNormal, "normal": D.Normal}


def _actor(distribution_class=TanhNormal, seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(MLP(in_features=OBSERVATION_DIM, out_features=2 * ACTION_DIM, num_cells=[16]),
                              NormalParamExtractor())
    return ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                              distribution_class=distribution_class, return_log_prob=True)


def _transitions(actor, batch=(3, 5), seed=1):
    """Recorded transitions of batch ``batch`` (2-D, like the loss's [G, U]): observations and sampled actions."""
    generator = torch.Generator().manual_seed(seed)
    td = TensorDict({"observation": torch.randn(*batch, OBSERVATION_DIM, generator=generator)}, list(batch))
    with torch.no_grad():
        return actor(td).select("observation", "action")


def _base_normal(actor, transitions):
    """Loc and scale of the actor's Gaussian, read from its own network (independent of the adapter)."""
    params = actor.module[0](transitions.select("observation").clone())
    return params["loc"], params["scale"]


def _independent_log_prob(name, loc, scale, action):
    """Each distribution's joint log-density from the Normal's formula (and the tanh change of variables)."""
    if name == "tanh_normal":
        pre_tanh = torch.atanh(action.clamp(-1 + 1e-6, 1 - 1e-6))
        return (D.Normal(loc, scale).log_prob(pre_tanh) - torch.log1p(-action.pow(2))).sum(-1)
    return D.Normal(loc, scale).log_prob(action).sum(-1)


def _gaussian_kl(loc, scale, ref_loc, ref_scale):
    return torch.log(ref_scale / scale) + (scale**2 + (loc - ref_loc) ** 2) / (2 * ref_scale**2) - 0.5


# ----------------------------------------------------------------------------- log_prob


@pytest.mark.parametrize("name", sorted(DISTRIBUTIONS))
def test_log_prob_equals_the_distributions_own_for_both_reductions(name):
    actor = _actor(DISTRIBUTIONS[name])
    policy = DistributionActor(actor)
    transitions = _transitions(actor)
    own = actor.get_dist(transitions.clone()).log_prob(transitions["action"])
    own = own.sum(-1) if own.ndim == transitions.batch_dims + 1 else own  # a plain Normal keeps the action dim
    assert policy.log_prob(transitions).shape == transitions.batch_size
    torch.testing.assert_close(policy.log_prob(transitions, reduction="sum"), own)
    torch.testing.assert_close(policy.log_prob(transitions, reduction="mean"), own / ACTION_DIM)


@pytest.mark.parametrize("name", sorted(DISTRIBUTIONS))
def test_log_prob_equals_the_closed_form_density(name):
    actor = _actor(DISTRIBUTIONS[name])
    transitions = _transitions(actor)
    loc, scale = _base_normal(actor, transitions)
    expected = _independent_log_prob(name, loc, scale, transitions["action"])
    torch.testing.assert_close(DistributionActor(actor).log_prob(transitions), expected, rtol=1e-4, atol=1e-4)


def test_log_prob_carries_gradients_to_the_wrapped_actor():
    actor = _actor()
    DistributionActor(actor).log_prob(_transitions(actor)).sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())


def test_the_default_reduction_is_the_adapters():
    actor = _actor(D.Normal)
    transitions = _transitions(actor)
    torch.testing.assert_close(DistributionActor(actor, reduction="mean").log_prob(transitions),
                               DistributionActor(actor).log_prob(transitions, reduction="mean"))


def test_log_prob_does_not_write_into_the_transitions():
    actor = _actor()
    transitions = _transitions(actor)
    DistributionActor(actor).log_prob(transitions)
    assert sorted(transitions.keys()) == ["action", "observation"]


# ----------------------------------------------------------------------------- moments and KL


@pytest.mark.parametrize("name", sorted(DISTRIBUTIONS))
def test_transition_moments_are_the_base_gaussians(name):
    actor = _actor(DISTRIBUTIONS[name])
    transitions = _transitions(actor)
    mean, std = DistributionActor(actor).transition_moments(transitions)
    loc, scale = _base_normal(actor, transitions)
    torch.testing.assert_close(mean, loc)
    torch.testing.assert_close(std, scale)


@pytest.mark.parametrize("reduction", ["sum", "mean"])
@pytest.mark.parametrize("name", sorted(DISTRIBUTIONS))
def test_kl_to_equals_torch_kl_divergence(name, reduction):
    actor = _actor(DISTRIBUTIONS[name])
    reference = perturbed_copy(actor)
    transitions = _transitions(actor)
    kl = DistributionActor(actor).kl_to(DistributionActor(reference), transitions, reduction=reduction)
    own = D.kl_divergence(actor.get_dist(transitions.clone()), reference.get_dist(transitions.clone()))
    own = own.sum(-1) if own.ndim == transitions.batch_dims + 1 else own
    torch.testing.assert_close(kl, own if reduction == "sum" else own / ACTION_DIM)
    # The Gaussian closed form on the base Normals (a KL is invariant under the shared tanh).
    loc, scale = _base_normal(actor, transitions)
    ref_loc, ref_scale = _base_normal(reference, transitions)
    expected = _gaussian_kl(loc, scale, ref_loc, ref_scale).sum(-1)
    torch.testing.assert_close(kl, expected if reduction == "sum" else expected / ACTION_DIM, rtol=1e-4, atol=1e-5)
    assert (kl > 0).all()


def _student_t_actor(seed=0, df=10.0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(MLP(in_features=OBSERVATION_DIM, out_features=2 * ACTION_DIM, num_cells=[16]),
                              NormalParamExtractor())
    return ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                              distribution_class=D.StudentT, distribution_kwargs={"df": df}, return_log_prob=True)


def _quadrature_kl(p, q, low=-60.0, high=60.0, points=200_001):
    """KL(p || q) of 1-D densities broadcast over a batch, by the trapezoid rule on a fine grid."""
    grid = torch.linspace(low, high, points, dtype=torch.float64).reshape(-1, *([1] * len(p.batch_shape)))
    log_p, log_q = p.log_prob(grid), q.log_prob(grid)
    return torch.trapezoid(log_p.exp() * (log_p - log_q), grid.squeeze(), dim=0)


def test_kl_to_without_a_closed_form_is_a_monte_carlo_estimate():
    actor = _student_t_actor()
    reference = perturbed_copy(actor, scale=0.2)
    transitions = _transitions(actor, batch=(2,))
    with pytest.raises(NotImplementedError):  # torch has no StudentT rule: the Monte Carlo path is taken
        D.kl_divergence(actor.get_dist(transitions.clone()), reference.get_dist(transitions.clone()))
    torch.manual_seed(0)
    kl = DistributionActor(actor, kl_samples=40_000).kl_to(DistributionActor(reference), transitions)

    def float64(dist):
        return D.StudentT(dist.df.double(), dist.loc.double(), dist.scale.double())

    with torch.no_grad():
        exact = _quadrature_kl(float64(actor.get_dist(transitions.clone())),
                               float64(reference.get_dist(transitions.clone()))).sum(-1)
    assert exact.min() > 0.01
    torch.testing.assert_close(kl.double(), exact, rtol=0.05, atol=2e-3)
    kl.sum().backward()  # reparameterized draws: a gradient reaches the actor
    assert all(p.grad is not None for p in actor.parameters())


def test_a_categorical_policy_uses_the_closed_form_and_has_no_gaussian_moments():
    torch.manual_seed(0)
    logits = TensorDictModule(torch.nn.Linear(OBSERVATION_DIM, 4), ["observation"], ["logits"])
    module = ProbabilisticTensorDictModule(in_keys=["logits"], out_keys=["action"], distribution_class=D.Categorical)
    actor = ProbabilisticTensorDictSequential(logits, module)
    reference = perturbed_copy(actor)
    transitions = _transitions(actor)
    policy = DistributionActor(actor)
    torch.testing.assert_close(policy.log_prob(transitions), actor.get_dist(transitions.clone()).log_prob(
        transitions["action"]))
    torch.testing.assert_close(policy.kl_to(DistributionActor(reference), transitions),
                               D.kl_divergence(actor.get_dist(transitions.clone()), reference.get_dist(transitions.clone())))
    with pytest.raises(TypeError, match=r"Categorical has no Gaussian moments.*kl_to"):
        policy.transition_moments(transitions)


# ----------------------------------------------------------------------------- forward: the recorded transition


def test_forward_records_the_sampled_transition_and_its_log_prob():
    actor = _actor(D.Normal)
    policy = DistributionActor(actor, reduction="mean")
    td = policy(TensorDict({"observation": torch.randn(6, OBSERVATION_DIM)}, [6]))
    record = td["step_transitions"]
    assert record.batch_size == (6, 1)
    torch.testing.assert_close(record["action"][:, 0], td["action"])
    torch.testing.assert_close(record["observation"][:, 0], td["observation"])
    expected = D.Normal(td["loc"], td["scale"]).log_prob(td["action"]).mean(-1)
    torch.testing.assert_close(record["log_prob"][:, 0], expected)
    assert (record["log_prob_reduction"] == LOG_PROB_REDUCTION_CODES["mean"]).all()


def test_forward_writes_the_log_prob_under_the_given_transition_keys():
    actor = _actor()
    keys = TransitionKeys(log_prob="sampling_log_density", log_prob_reduction="sampling_reduction")
    td = DistributionActor(actor, keys=keys, transitions_key="recorded")(
        TensorDict({"observation": torch.randn(2, OBSERVATION_DIM)}, [2]))
    assert {"sampling_log_density", "sampling_reduction"} <= set(td["recorded"].keys())


# ----------------------------------------------------------------------------- inside the losses


def _groups(actor, num_groups=3, group_size=4, steps=2, seed=0):
    """A trajectory-group batch of recorded transitions from the adapter itself."""
    generator = torch.Generator().manual_seed(seed)
    policy = DistributionActor(actor)
    observation = torch.randn(num_groups, 1, steps, OBSERVATION_DIM, generator=generator)
    td = TensorDict({"observation": observation.expand(num_groups, group_size, steps, OBSERVATION_DIM).clone()},
                    [num_groups, group_size, steps])
    with torch.no_grad():
        record = policy(td)["step_transitions"].squeeze(-1)
    reward = torch.randn(num_groups, group_size, generator=generator)
    return independent_groups(record, reward)


@pytest.mark.parametrize("name", sorted(DISTRIBUTIONS))
def test_a_plain_normal_over_a_multi_dim_action_scores_through_the_adapter(name):
    actor = _actor(DISTRIBUTIONS[name])
    td = _groups(actor)
    for loss in (TrajectoryMatchingLoss(DistributionActor(actor)), FlowGRPOLoss(DistributionActor(actor))):
        out = loss(td)
        assert torch.isfinite(out[next(key for key in out.keys() if key.startswith("loss_"))])
    # FlowGRPO's on-policy ratio is 1: the recomputed log-density is the recorded one.
    torch.testing.assert_close(FlowGRPOLoss(DistributionActor(actor))(td)["ratio_mean"], torch.tensor(1.0))


def test_a_bare_plain_normal_actor_is_refused_with_the_adapter_named():
    actor = _actor(D.Normal)
    td = _groups(actor)
    with pytest.raises(ValueError, match=r"log_prob returned shape \(3, 8, 2\).*wrap it in "
                                         r"torchrl_tmpo\.modules\.DistributionActor"):
        TrajectoryMatchingLoss(actor)(td)
    with pytest.raises(ValueError, match=r"reduction=.*DistributionActor"):
        TrajectoryMatchingLoss(actor, score_reduction="mean")


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_the_losses_reference_kl_is_the_mean_kl_divergence(reduction):
    actor = _actor(IndependentNormal)
    reference = perturbed_copy(actor)
    td = _groups(actor)
    if reduction == "mean":
        td["transitions"]["log_prob"] = DistributionActor(actor).log_prob(td["transitions"], reduction="mean").detach()
        td["transitions"]["log_prob_reduction"].fill_(LOG_PROB_REDUCTION_CODES["mean"])
    transitions = td["transitions"]
    expected = D.kl_divergence(actor.get_dist(transitions.clone()), reference.get_dist(transitions.clone())).mean()
    expected = expected if reduction == "sum" else expected / ACTION_DIM
    for make_loss in (TrajectoryMatchingLoss, FlowGRPOLoss):
        loss = make_loss(DistributionActor(actor), reference_actor=DistributionActor(reference), kl_to_ref_coeff=0.5,
                         score_reduction=reduction)
        out = loss(td)
        torch.testing.assert_close(out["kl_to_ref"], expected.detach())
        torch.testing.assert_close(out["loss_kl_to_ref"], 0.5 * expected.detach())


@pytest.mark.parametrize("make_loss", [TrajectoryMatchingLoss, FlowGRPOLoss], ids=["tm", "grpo"])
def test_micro_batch_gives_the_one_pass_gradient_with_the_adapter(make_loss):
    actor = _actor(TanhNormal)
    reference = DistributionActor(perturbed_copy(actor))
    td = _groups(actor)
    grads = []
    for micro_batch in (None, 5):
        actor.zero_grad()
        loss = make_loss(DistributionActor(actor), reference_actor=reference, kl_to_ref_coeff=0.3,
                         micro_batch=micro_batch)
        out = loss(td)
        sum(value for key, value in out.items() if key.startswith("loss_")).backward()
        grads.append([p.grad.clone() for p in actor.parameters()])
    for one_pass, two_pass in zip(*grads):
        torch.testing.assert_close(two_pass, one_pass, rtol=1e-4, atol=1e-6)


def test_a_reference_kl_to_a_non_adapter_is_refused():
    actor = _actor()
    td = _groups(actor)
    from torchrl_tmpo.toys import GaussianStepActor

    loss = TrajectoryMatchingLoss(DistributionActor(actor), reference_actor=GaussianStepActor(event_dim=2),
                                  kl_to_ref_coeff=0.1)
    with pytest.raises(TypeError, match=r"kl_to needs a reference DistributionActor.*GaussianStepActor"):
        loss(td)


# ----------------------------------------------------------------------------- bad input


def test_a_module_without_get_dist_is_refused():
    with pytest.raises(TypeError, match=r"needs a TorchRL stochastic policy with get_dist.*Linear has none"):
        DistributionActor(torch.nn.Linear(2, 2))


@pytest.mark.parametrize("kwargs, error, message", [
    ({"reduction": "max"}, ValueError, r"reduction must be one of \('sum', 'mean'\), got 'max'\."),
    ({"kl_samples": 0}, ValueError, r"kl_samples must be an integer >= 1, got 0\."),
    ({"kl_samples": True}, TypeError, r"kl_samples must be an integer, got True \(bool\)\."),
    ({"kl_samples": 4.0}, TypeError, r"kl_samples must be an integer, got 4.0 \(float\)\."),
])
def test_bad_settings_are_refused(kwargs, error, message):
    with pytest.raises(error, match=message):
        DistributionActor(_actor(), **kwargs)


def test_missing_entries_are_named():
    actor = _actor()
    policy = DistributionActor(actor)
    transitions = _transitions(actor)
    with pytest.raises(KeyError, match=r"scores the action at 'action'.*entries are: observation"):
        policy.log_prob(transitions.exclude("action"))
    with pytest.raises(KeyError, match=r"reads \['observation'\].*entries are: action"):
        policy.log_prob(transitions.exclude("observation"))
