"""The trust region to the behaviour policy (``trust_region=``, modes ``"mask"`` and ``"lagrange"``).

Each test compares against an independent computation: ``torch.distributions.kl_divergence``
of Normals built by hand from the actor's network, the loss without a trust region (on-policy,
and with the masked transitions detached by a wrapper actor), one-pass float64 graphs, or a
multi-epoch run without the trust region.
"""

import copy
import math
import warnings

import pytest
import torch
from conftest import gaussian_groups, make_gaussian_actor, parameter_grads
from tensordict import TensorDict
from torch import distributions as D
from torch import nn

from torchrl_tmpo import FlowGRPOLoss, TrajectoryMatchingLoss
from torchrl_tmpo.trainers import train_step

WEIGHT = ("trajectories", "path_weight")
LOSSES = {"tm": TrajectoryMatchingLoss, "grpo": FlowGRPOLoss}


@pytest.fixture
def float64():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def _total(out):
    return sum(value for key, value in out.items() if key.startswith("loss_"))


def _batch(actor, finish_early=True, **kwargs):
    """A batch whose odd trajectories stop after two steps: their last transition is read by no path."""
    td = gaussian_groups(actor, **kwargs)
    if finish_early:
        td[WEIGHT][:, ::2, 2:] = 0.0
    return td


def _perturb(actor, scale, seed=3):
    with torch.no_grad():
        generator = torch.Generator().manual_seed(seed)
        for tensor in [*actor.parameters(), *actor.buffers()]:
            tensor.add_(scale * torch.randn(tensor.shape, generator=generator, dtype=tensor.dtype))


def _hand_moments(actor, transitions):
    """GaussianStepActor's moments written from its network: ``x + net([x, t])`` and ``exp(log_std)``."""
    x, t = transitions["x"], transitions["t"]
    mean = x + actor.net(torch.cat([x, t.unsqueeze(-1)], -1))
    return mean, actor.log_std.exp().expand_as(mean)


def _used(td):
    """``[G, U]`` transitions some path reads with a non-zero weight, by loops."""
    index, weight = td["trajectories", "path_index"], td[WEIGHT]
    used = torch.zeros(td["transitions"].batch_size, dtype=torch.bool)
    for g in range(index.shape[0]):
        for k in range(index.shape[1]):
            for step in range(index.shape[2]):
                if weight[g, k, step] != 0:
                    used[g, index[g, k, step]] = True
    return used


def _hand_kl(behaviour, current, transitions, reduction="sum"):
    """KL(behaviour || current) per transition, from torch.distributions, reduced over the event dim."""
    with torch.no_grad():
        kl = D.kl_divergence(D.Normal(*_hand_moments(behaviour, transitions)),
                             D.Normal(*_hand_moments(current, transitions)))
    return kl.sum(-1) if reduction == "sum" else kl.mean(-1)


class RowMaskedActor(nn.Module):
    """Wraps an actor; the log-densities of the rows in ``frozen`` are detached (by a ``row_id`` entry)."""

    def __init__(self, actor, frozen):
        super().__init__()
        self.actor, self.frozen = actor, frozen.reshape(-1)

    def log_prob(self, transitions, *, reduction="sum"):
        log_prob = self.actor.log_prob(transitions, reduction=reduction)
        frozen = self.frozen[transitions["row_id"]]
        return torch.where(frozen, log_prob.detach(), log_prob)


# ----------------------------------------------------------------------------- the KL


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_the_kl_is_the_gaussian_kl_of_behaviour_to_current_on_used_transitions(float64, reduction):
    actor = make_gaussian_actor(learn_std=True)
    behaviour = copy.deepcopy(actor)
    td = _batch(actor, reduction=reduction)
    used = _used(td)
    assert 0 < used.sum() < used.numel()
    FlowGRPOLoss(actor, trust_region=1.0, score_reduction=reduction).cache_behaviour_moments(td)
    # The cache: the behaviour moments at the used transitions, 0 / 1 at the others.
    loc, scale = _hand_moments(behaviour, td["transitions"])
    torch.testing.assert_close(td["transitions", "behaviour_loc"][used], loc[used].detach(), atol=1e-12, rtol=0)
    torch.testing.assert_close(td["transitions", "behaviour_scale"][used], scale[used].detach(), atol=1e-12, rtol=0)
    assert (td["transitions", "behaviour_loc"][~used] == 0).all()
    assert (td["transitions", "behaviour_scale"][~used] == 1).all()

    _perturb(actor, 0.1)
    expected = _hand_kl(behaviour, actor, td["transitions"], reduction)[used]
    assert expected.min() > 0
    distinct = expected.unique()  # sorted (a group's first steps share their state: equal KLs)
    for quantile in (0.2, 0.5, 0.8):
        position = int(quantile * len(distinct))
        delta = float(distinct[position - 1] + distinct[position]) / 2  # between two KLs: no tie
        loss = FlowGRPOLoss(actor, trust_region=delta, score_reduction=reduction)
        with torch.no_grad():
            out = loss(td)
        torch.testing.assert_close(out["trust_region_kl"], expected.mean(), atol=1e-12, rtol=0)
        above = (expected > delta).double().mean().item()  # the used transitions beyond delta
        assert 0 < above < 1
        assert out["trust_region_masked_fraction"].item() == pytest.approx(above, abs=1e-12)


# ----------------------------------------------------------------------------- on-policy: nothing changes


@pytest.mark.parametrize("micro_batch", [None, 5], ids=["one-pass", "micro-batch"])
@pytest.mark.parametrize("mode", ["mask", "lagrange"])
@pytest.mark.parametrize("name", sorted(LOSSES))
def test_on_the_behaviour_policy_the_loss_is_the_loss_without_a_trust_region(float64, name, mode, micro_batch):
    actor = make_gaussian_actor(learn_std=True)
    td = _batch(actor)
    plain = LOSSES[name](actor, micro_batch=micro_batch)
    expected = plain(td.clone())
    _total(expected).backward()
    expected_grads = parameter_grads(actor)
    actor.zero_grad()
    loss = LOSSES[name](actor, micro_batch=micro_batch, trust_region=0.01, trust_region_mode=mode)
    out = loss(td)  # the first forward: caches the behaviour moments, then compares with them
    _total(out).backward()
    assert out["trust_region_kl"].item() == 0.0
    if mode == "mask":
        assert out["trust_region_masked_fraction"].item() == 0.0
    else:
        assert out["loss_trust_region"].item() == 0.0
    for key, value in expected.items():
        assert torch.equal(out[key], value), key
    for got, want in zip(parameter_grads(actor), expected_grads):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=0)


# ----------------------------------------------------------------------------- the mask


@pytest.mark.parametrize("micro_batch", [None, 4], ids=["one-pass", "micro-batch"])
@pytest.mark.parametrize("name", sorted(LOSSES))
def test_the_mask_drops_exactly_the_transitions_beyond_delta(float64, name, micro_batch):
    actor = make_gaussian_actor(learn_std=True)
    behaviour = copy.deepcopy(actor)
    td = _batch(actor)
    groups, steps = td["transitions"].batch_size
    td["transitions", "row_id"] = torch.arange(groups * steps).reshape(groups, steps)
    LOSSES[name](actor, trust_region=1.0).cache_behaviour_moments(td)
    _perturb(actor, 0.05)
    used = _used(td)
    kl = _hand_kl(behaviour, actor, td["transitions"])
    distinct = kl[used].unique()
    middle = len(distinct) // 2
    delta = float(distinct[middle - 1] + distinct[middle]) / 2
    frozen = (kl > delta) & used
    assert 0 < frozen.sum() < used.sum()

    masked = LOSSES[name](RowMaskedActor(actor, frozen))(td.clone())  # the plain loss, masked rows detached
    _total(masked).backward()
    expected_grads = parameter_grads(actor)
    actor.zero_grad()
    out = LOSSES[name](actor, trust_region=delta, micro_batch=micro_batch)(td)
    _total(out).backward()
    for key, value in masked.items():
        torch.testing.assert_close(out[key], value, atol=1e-10, rtol=0)
    for got, want in zip(parameter_grads(actor), expected_grads):
        torch.testing.assert_close(got, want, atol=1e-10, rtol=0)
    assert out["trust_region_masked_fraction"].item() == pytest.approx(frozen.sum().item() / used.sum().item())
    # The test is not vacuous: without the mask the gradient differs.
    actor.zero_grad()
    _total(LOSSES[name](actor)(td)).backward()
    assert any(not torch.allclose(got, want) for got, want in zip(parameter_grads(actor), expected_grads))


@pytest.mark.parametrize("mode", ["mask", "lagrange"])
@pytest.mark.parametrize("name", sorted(LOSSES))
def test_micro_batch_gives_the_one_pass_outputs_and_gradient(float64, name, mode):
    actor = make_gaussian_actor(learn_std=True)
    td = _batch(actor)
    LOSSES[name](actor, trust_region=1.0).cache_behaviour_moments(td)
    _perturb(actor, 0.05)
    results = []
    for micro_batch in (None, 5):
        actor.zero_grad()
        loss = LOSSES[name](actor, trust_region=0.05, trust_region_mode=mode, micro_batch=micro_batch)
        if mode == "lagrange":
            loss.trust_region_multiplier.fill_(3.0)
        out = loss(td)
        _total(out).backward()
        results.append((out, parameter_grads(actor)))
    (one_pass, one_pass_grads), (two_pass, two_pass_grads) = results
    assert set(one_pass.keys()) == set(two_pass.keys())
    for key, value in one_pass.items():
        torch.testing.assert_close(two_pass[key], value, atol=1e-10, rtol=0)
    for got, want in zip(two_pass_grads, one_pass_grads):
        torch.testing.assert_close(got, want, atol=1e-10, rtol=0)
    if mode == "mask":
        assert 0 < one_pass["trust_region_masked_fraction"] < 1
    else:
        assert one_pass["loss_trust_region"] > 0


# ----------------------------------------------------------------------------- the cache


def test_the_behaviour_moments_are_cached_once_and_survive_updates():
    actor = make_gaussian_actor(learn_std=True)
    td = _batch(actor)
    loss = TrajectoryMatchingLoss(actor, trust_region=0.05)
    assert ("transitions", "behaviour_loc") not in td.keys(True)
    optimizer = torch.optim.SGD(actor.parameters(), lr=0.01)
    out = train_step(loss, optimizer, td, num_epochs=1)
    assert out["trust_region_kl"].item() == 0.0
    loc, scale = td["transitions", "behaviour_loc"], td["transitions", "behaviour_scale"]
    saved = loc.clone(), scale.clone()
    for _ in range(3):
        out = train_step(loss, optimizer, td, num_epochs=1)
    assert td["transitions", "behaviour_loc"].data_ptr() == loc.data_ptr()  # not rewritten
    assert torch.equal(td["transitions", "behaviour_loc"], saved[0])
    assert torch.equal(td["transitions", "behaviour_scale"], saved[1])
    assert out["trust_region_kl"].item() > 0  # the policy moved away from the cached one
    # An explicit cache is read as it is, never overwritten by a forward.
    fresh = _batch(actor, seed=1)
    loss.cache_behaviour_moments(fresh)
    cached = fresh["transitions", "behaviour_loc"]
    train_step(loss, optimizer, fresh)
    assert fresh["transitions", "behaviour_loc"] is cached


def test_a_locked_batch_is_not_written_and_warns_once():
    actor = make_gaussian_actor()
    td = _batch(actor).lock_()
    loss = FlowGRPOLoss(actor, trust_region=0.05, micro_batch=4)
    with pytest.warns(UserWarning, match=r"could not be cached in this batch \(a locked batch\).*cache_behaviour"):
        out = loss(td)
    _total(out).backward()
    assert ("transitions", "behaviour_loc") not in td.keys(True)
    assert out["trust_region_kl"].item() == 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loss(td)  # warned once per loss


# ----------------------------------------------------------------------------- the Lagrange multiplier


def test_the_lagrange_multiplier_follows_the_dual_step_and_round_trips():
    actor = make_gaussian_actor(learn_std=True)
    td = _batch(actor)
    loss = FlowGRPOLoss(actor, trust_region=0.05, trust_region_mode="lagrange", trust_region_multiplier=2.0)
    out = loss(td)  # on-policy: KL 0, the constraint is slack: halved
    assert out["trust_region_multiplier"].item() == 2.0  # the value this forward used
    assert loss.trust_region_multiplier.item() == 1.0
    _perturb(actor, 0.2)
    with torch.no_grad():
        kl = loss(td)["trust_region_kl"].item()  # no update under no_grad
    assert loss.trust_region_multiplier.item() == 1.0
    assert kl > 2 * 0.05
    loss(td)  # KL above 2 delta: doubled (the step is clamped)
    assert loss.trust_region_multiplier.item() == 2.0
    loss.eval()
    loss(td)
    assert loss.trust_region_multiplier.item() == 2.0  # no update in eval mode
    loss.train()
    # Between delta and 2 delta: m *= 2 ** (KL / delta - 1).
    within = FlowGRPOLoss(actor, trust_region=kl / 1.5, trust_region_mode="lagrange")
    within(td)
    assert within.trust_region_multiplier.item() == pytest.approx(2**0.5, rel=1e-5)
    below = FlowGRPOLoss(actor, trust_region=kl * 4, trust_region_mode="lagrange")
    below(td)
    assert below.trust_region_multiplier.item() == pytest.approx(2**-0.75, rel=1e-5)
    # Clamped to [1e-6, 1e6].
    loss.trust_region_multiplier.fill_(1e6)
    loss(td)
    assert loss.trust_region_multiplier.item() == pytest.approx(1e6)
    # state_dict round trip.
    loss.trust_region_multiplier.fill_(7.5)
    assert "trust_region_multiplier" in loss.state_dict()
    restored = FlowGRPOLoss(make_gaussian_actor(seed=1, learn_std=True), trust_region=0.05,
                            trust_region_mode="lagrange")
    restored.load_state_dict(loss.state_dict())
    assert restored.trust_region_multiplier.item() == 7.5


def test_the_lagrange_term_is_the_multiplier_times_the_mean_kl_with_its_gradient(float64):
    actor = make_gaussian_actor(learn_std=True)
    behaviour = copy.deepcopy(actor)
    td = _batch(actor)
    loss = TrajectoryMatchingLoss(actor, trust_region=0.05, trust_region_mode="lagrange")
    loss.cache_behaviour_moments(td)
    _perturb(actor, 0.05)
    loss.trust_region_multiplier.fill_(3.0)
    out = loss(td)
    used = _used(td)
    x, t = td["transitions", "x"][used], td["transitions", "t"][used]
    mean = x + actor.net(torch.cat([x, t.unsqueeze(-1)], -1))
    with torch.no_grad():
        loc = x + behaviour.net(torch.cat([x, t.unsqueeze(-1)], -1))
    hand = 3.0 * D.kl_divergence(D.Normal(loc, behaviour.log_std.exp()), D.Normal(mean, actor.log_std.exp())).sum(-1).mean()
    torch.testing.assert_close(out["loss_trust_region"], hand, atol=1e-12, rtol=0)
    assert out["trust_region_multiplier"].item() == 3.0
    got = torch.autograd.grad(out["loss_trust_region"], list(actor.parameters()))
    want = torch.autograd.grad(hand, list(actor.parameters()))
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, atol=1e-12, rtol=0)


# ----------------------------------------------------------------------------- behaviour over epochs


def _kl_over_epochs(trust_region, mode, delta, epochs=10):
    """The mean KL to the behaviour policy after each of ``epochs`` SGD steps on one batch."""
    actor = make_gaussian_actor()
    td = gaussian_groups(actor, num_groups=4, group_size=8)
    probe = TrajectoryMatchingLoss(actor, trust_region=delta)
    probe.cache_behaviour_moments(td)
    loss = TrajectoryMatchingLoss(actor, trust_region=trust_region, trust_region_mode=mode)
    optimizer = torch.optim.SGD(actor.parameters(), lr=0.005)
    kls = []
    for _ in range(epochs):
        train_step(loss, optimizer, td)
        with torch.no_grad():
            kls.append(probe(td)["trust_region_kl"].item() / delta)
    return kls


def test_many_epochs_on_one_batch_stay_near_delta_with_the_trust_region():
    # The matching loss fits the K samples' weights exactly: without a trust region the KL to
    # the behaviour policy keeps growing over the epochs; each mode holds it near delta.
    delta = 0.02
    free = _kl_over_epochs(None, "mask", delta)
    masked = _kl_over_epochs(delta, "mask", delta)
    lagrange = _kl_over_epochs(delta, "lagrange", delta)
    assert free[-1] > 8 and free[-1] > free[len(free) // 2]  # in units of delta: far beyond, still growing
    # The mask stops each transition one step past delta: never beyond a few delta.
    assert max(masked) < 3 < free[-1] / 2
    # The multiplier needs a few epochs to grow (x2 per step at most), then brings the KL back.
    assert lagrange[-1] < 2
    assert sum(lagrange) < sum(free) / 2


# ----------------------------------------------------------------------------- other actors


def test_a_torchrl_tanh_normal_actor_uses_the_kl_of_its_base_normal():
    from tensordict.nn import NormalParamExtractor, TensorDictModule
    from torchrl.modules import MLP, ProbabilisticActor, TanhNormal

    from torchrl_tmpo.data import independent_groups
    from torchrl_tmpo.modules import DistributionActor

    torch.manual_seed(0)
    net = nn.Sequential(MLP(in_features=3, out_features=4, num_cells=[16]), NormalParamExtractor())
    actor = ProbabilisticActor(TensorDictModule(net, ["observation"], ["loc", "scale"]), in_keys=["loc", "scale"],
                               distribution_class=TanhNormal, return_log_prob=True)
    behaviour = copy.deepcopy(actor)
    generator = torch.Generator().manual_seed(1)
    observation = torch.randn(3, 1, 2, 3, generator=generator).expand(3, 4, 2, 3).clone()
    with torch.no_grad():
        record = DistributionActor(actor)(TensorDict({"observation": observation}, [3, 4, 2]))
    td = independent_groups(record["step_transitions"].squeeze(-1), torch.randn(3, 4, generator=generator))
    for mode in ("mask", "lagrange"):
        loss = FlowGRPOLoss(DistributionActor(actor), trust_region=0.01, trust_region_mode=mode)
        batch = td.clone()
        assert loss(batch)["trust_region_kl"].item() == 0.0  # caches the behaviour policy
        _perturb(actor, 0.1, seed=int(mode == "mask"))
        out = loss(batch)
        _total(out).backward()
        transitions = batch["transitions"]
        with torch.no_grad():
            old = behaviour.module[0](transitions.select("observation").clone())
            new = actor.module[0](transitions.select("observation").clone())
        expected = D.kl_divergence(D.Normal(old["loc"], old["scale"]), D.Normal(new["loc"], new["scale"]))
        torch.testing.assert_close(out["trust_region_kl"], expected.sum(-1).mean(), rtol=1e-5, atol=1e-7)
        assert out["trust_region_kl"] > 0
        behaviour = copy.deepcopy(actor)


# ----------------------------------------------------------------------------- bad input


class NoMomentsActor(nn.Module):
    def __init__(self):
        super().__init__()
        self.inner = make_gaussian_actor()

    def log_prob(self, transitions, *, reduction="sum"):
        return self.inner.log_prob(transitions, reduction=reduction)


@pytest.mark.parametrize("name", sorted(LOSSES))
def test_an_actor_without_transition_moments_is_refused(name):
    with pytest.raises(TypeError, match=r"trust_region needs transition_moments.*NoMomentsActor has none"):
        LOSSES[name](NoMomentsActor(), trust_region=0.1)
    LOSSES[name](NoMomentsActor())  # fine without a trust region


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"trust_region": 0.0}, ValueError, r"trust_region must be a finite number > 0, got 0.0"),
        ({"trust_region": -1.0}, ValueError, r"trust_region must be a finite number > 0, got -1.0"),
        ({"trust_region": math.nan}, ValueError, r"trust_region must be a finite number"),
        ({"trust_region": True}, TypeError, r"trust_region must be a real number"),
        ({"trust_region": 0.1, "trust_region_mode": "clip"}, ValueError,
         r"trust_region_mode must be one of \('mask', 'lagrange'\), got 'clip'"),
        ({"trust_region": 0.1, "trust_region_multiplier": 2.0}, ValueError,
         r"trust_region_multiplier is the initial multiplier of trust_region_mode='lagrange'"),
        ({"trust_region_mode": "lagrange", "trust_region_multiplier": 2.0}, ValueError,
         r"trust_region_multiplier is the initial multiplier.*trust_region=None"),
        ({"trust_region": 0.1, "trust_region_mode": "lagrange", "trust_region_multiplier": 0.0}, ValueError,
         r"trust_region_multiplier must be a finite number"),
    ],
)
def test_bad_settings_are_refused(kwargs, error, message):
    with pytest.raises(error, match=message):
        FlowGRPOLoss(make_gaussian_actor(), **kwargs)


def test_a_bad_mode_is_refused_by_the_matching_loss_too():
    with pytest.raises(ValueError, match=r"trust_region_mode must be one of"):
        TrajectoryMatchingLoss(make_gaussian_actor(), trust_region=0.1, trust_region_mode="clip")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: t.update({"behaviour_loc": torch.zeros(*t.batch_size, 2),
                             "behaviour_scale": torch.ones(*t.batch_size, 2)}),
         r"'behaviour_loc' inside 'transitions' \(the cached behaviour mean\) has event shape \(2,\), but "
         r"GaussianStepActor.transition_moments returns means of event shape \(3,\)"),
        (lambda t: t.set("behaviour_scale", torch.ones(*t.batch_size, 2)),
         r"'behaviour_scale' inside 'transitions' \(the cached behaviour std\) has shape \(4, 18, 2\), which does "
         r"not broadcast to the shape \(4, 18, 3\) of 'behaviour_loc'"),
        (lambda t: t.del_("behaviour_scale"),
         r"'behaviour_loc' inside 'transitions' is present but 'behaviour_scale' is not"),
        (lambda t: t.set("behaviour_scale", torch.zeros(*t.batch_size, 3)),
         r"'behaviour_scale' inside 'transitions' has 216 value\(s\) at used transitions that are not finite and > 0"),
        (lambda t: t.set("behaviour_loc", torch.full((*t.batch_size, 3), math.nan)),
         r"'behaviour_loc' inside 'transitions' has 216 value\(s\) at used transitions that are not finite"),
    ],
    ids=["loc-event-shape", "scale-shape", "one-of-two", "zero-scale", "nan-loc"],
)
def test_bad_cached_moments_are_named(edit, message):
    actor = make_gaussian_actor()
    td = _batch(actor, finish_early=False)
    loss = FlowGRPOLoss(actor, trust_region=0.1)
    loss.cache_behaviour_moments(td)
    edit(td["transitions"])
    with pytest.raises(ValueError, match=message):
        loss(td)


def test_a_std_with_singleton_event_dims_broadcasts(float64):
    actor = make_gaussian_actor()  # a fixed std, the same in every dim
    td = _batch(actor, finish_early=False)
    loss = FlowGRPOLoss(actor, trust_region=0.1)
    loss.cache_behaviour_moments(td)
    td["transitions", "behaviour_scale"] = td["transitions", "behaviour_scale"][..., :1].clone()
    _perturb(actor, 0.05)
    with torch.no_grad():
        narrow = loss(td)["trust_region_kl"]
    assert narrow > 0
    full = td.clone()
    full["transitions", "behaviour_scale"] = full["transitions", "behaviour_scale"].expand(*td["transitions"].batch_size, 3)
    with torch.no_grad():
        torch.testing.assert_close(narrow, loss(full)["trust_region_kl"], atol=0, rtol=0)


def test_cache_behaviour_moments_needs_a_trust_region_and_the_grouped_layout():
    actor = make_gaussian_actor()
    td = _batch(actor)
    with pytest.raises(ValueError, match=r"FlowGRPOLoss has no trust_region; cache_behaviour_moments"):
        FlowGRPOLoss(actor).cache_behaviour_moments(td)
    flat_layout = TensorDict({"transitions": td["transitions"].reshape(-1)[:4], "group_id": torch.arange(4),
                              "trajectories": TensorDict({"episode_reward": torch.zeros(4)}, [4])}, [4])
    with pytest.raises(ValueError, match=r"cache_behaviour_moments needs the grouped layout"):
        FlowGRPOLoss(actor, trust_region=0.1).cache_behaviour_moments(flat_layout)


def test_out_keys_list_the_trust_region_outputs():
    actor = make_gaussian_actor()
    td = _batch(actor)
    for mode, keys in (("mask", {"trust_region_kl", "trust_region_masked_fraction"}),
                       ("lagrange", {"loss_trust_region", "trust_region_kl", "trust_region_multiplier"})):
        for cls in LOSSES.values():
            loss = cls(actor, trust_region=0.1, trust_region_mode=mode)
            out = loss(td.clone())
            assert set(out.keys()) == set(loss.out_keys)
            assert keys <= set(loss.out_keys)
            assert not {"trust_region_kl"} & set(cls(actor).out_keys)
