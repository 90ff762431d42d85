"""FlowSampler.step is the one sampler step: sample() loops over it and the tree only manages its
frontier; per-step time math stays on scalars and the moment checks sync once per run (issue 11)."""

import pytest
import torch

from torchrl_tmpo.collectors import FixedScheduler, TreeCollector
from torchrl_tmpo.modules import (
    DDIM,
    EulerODE,
    FlowNoise,
    FlowSampler,
    FlowSDE,
    MLPVelocity,
    MomentGuard,
    NoiseHead,
    sinusoidal_time_embedding,
)

from conftest import NaNBelow  # noqa: E402

KERNELS = {
    "flow_sde": lambda: (FlowSDE(0.7), None),
    "flow_noise": lambda: (FlowNoise(NoiseHead((2,), hidden=8, cond_dim=0), 0.05, 0.5), None),
    "ddim": lambda: (DDIM(1.0), DDIM(0.0)),
}


def _sampler(kernel="flow_sde", num_steps=6, cond_dim=3, seed=0, **kwargs):
    torch.manual_seed(seed)
    transition, solver = KERNELS[kernel]()
    return FlowSampler(MLPVelocity(2, hidden=16, cond_dim=cond_dim), transition, solver=solver, event_shape=(2,),
                       num_steps=num_steps, **kwargs)


# Entries computed by the network compare with a float32 tolerance: the tree evaluates G rows
# before the branch level and the plain run G * b, and a BLAS may round another batch size
# differently in the last bit. Everything else must be identical.
NETWORK_ENTRIES = {"x", "x_next", "log_prob"}


@pytest.mark.parametrize("kernel", sorted(KERNELS))
@pytest.mark.parametrize("level", [0, 3, 4])  # DDIM cannot branch at its last step (std 0)
def test_tree_leaves_and_records_equal_a_plain_sampler_run_with_the_same_noises(kernel, level):
    sampler = _sampler(kernel)
    groups, b = 2, 3
    contexts = torch.randn(groups, 3)
    tree = TreeCollector(sampler, contexts, reward_fn=lambda x: x[..., 0], branch_factor=b,
                         scheduler=FixedScheduler([level], sampler.num_steps), seed=0)
    td = tree.expand(contexts, [level])
    # The tree's noise stream: the roots, then the b children of every node at the level.
    generator = torch.Generator().manual_seed(0)
    root = torch.randn(groups, 2, generator=generator)
    children = torch.randn(groups * b, 2, generator=generator)
    assert torch.equal(td["root_noise"], root)
    # The same step sampled by the plain sampler: every root repeated b times, one stochastic step.
    plain = FlowSampler(sampler.velocity_net, sampler.kernel, solver=sampler.solver, event_shape=(2,),
                        num_steps=sampler.num_steps, stochastic_steps=[level])
    final, transitions = plain.sample(contexts.repeat_interleave(b, 0), noise=root.repeat_interleave(b, 0),
                                      step_noise=[children])
    torch.testing.assert_close(td["trajectories", "sample"], final.reshape(groups, b, 2), rtol=1e-6, atol=1e-6)
    records, expected = td["transitions"], transitions.reshape(groups, b)
    assert set(records.keys()) == set(expected.keys())
    for key in expected.keys():
        if key in NETWORK_ENTRIES:
            torch.testing.assert_close(records[key], expected[key], rtol=1e-6, atol=1e-6)
        else:
            assert torch.equal(records[key], expected[key]), key


def test_sample_is_its_steps_chained():
    sampler = _sampler(stochastic_steps=[1, 4])
    cond = torch.randn(3, 3)
    final, transitions = sampler.sample(cond, generator=torch.Generator().manual_seed(2))
    generator = torch.Generator().manual_seed(2)
    x, records = torch.randn(3, 2, generator=generator), []
    for k in range(sampler.num_steps):
        x, record = sampler.step(x, k, cond, generator=generator)
        if record is not None:
            records.append(record)
    assert torch.equal(x, final)
    assert (torch.stack(records, 1) == transitions).all()


def test_step_branches_children_with_their_own_noise():
    sampler = _sampler(cond_dim=0)
    x = torch.randn(2, 2)
    noise = torch.randn(6, 2)
    children, record = sampler.step(x, 2, num_children=3, noise=noise)
    mean, std = sampler.step_moments(x, sampler.times[2].expand(2), sampler.times[3].expand(2))
    torch.testing.assert_close(children, mean.repeat_interleave(3, 0) + std.repeat_interleave(3, 0) * noise)
    assert torch.equal(record["x"], x.repeat_interleave(3, 0)) and torch.equal(record["x_next"], children)
    torch.testing.assert_close(sampler.log_prob(record), record["log_prob"], atol=1e-5, rtol=0)


@pytest.mark.parametrize("kwargs, error, pattern", [
    ({"k": 6}, ValueError, r"k must lie in \[0, 6\), got 6"),
    ({"k": 1.0}, TypeError, r"k must be an integer, got 1.0"),
    ({"k": 1, "num_children": 0}, ValueError, r"num_children must be an integer >= 1, got 0"),
    ({"k": 1, "stochastic": False, "num_children": 2}, ValueError, r"step 1 is deterministic: .* num_children=2"),
    ({"k": 1, "noise": torch.zeros(3, 2)}, ValueError, r"noise has shape \(3, 2\), expected \(2, 2\)"),
])
def test_step_refuses_bad_arguments(kwargs, error, pattern):
    with pytest.raises(error, match=pattern):
        _sampler(cond_dim=0).step(torch.zeros(2, 2), **kwargs)


def test_the_deferred_check_names_the_first_failing_step_not_a_later_one():
    # times 1, 0.8, 0.6, 0.4, 0.2, 0: steps 3 and 4 are NaN; the error must name step 3.
    sampler = FlowSampler(NaNBelow(0.5), FlowSDE(0.7), event_shape=(2,), num_steps=5, stochastic_steps=[4])
    expected = r"step 3 \(t=0.400000006 -> 0.200000003\) has a non-finite mean \(nan\) under EulerODE"
    with pytest.raises(ValueError, match=expected):
        sampler.sample(batch_size=2)
    tree = TreeCollector(sampler, None, reward_fn=lambda x: x[..., 0], branch_factor=2,
                         scheduler=FixedScheduler([4], 5), groups_per_batch=2, seed=0)
    with pytest.raises(ValueError, match=expected):
        tree.expand(None, [4])


def test_moments_are_checked_once_per_sample_and_once_per_tree(monkeypatch):
    calls = []
    original = MomentGuard.check
    monkeypatch.setattr(MomentGuard, "check", lambda self: calls.append(len(self._verdicts)) or original(self))
    sampler = _sampler(cond_dim=0)
    sampler.sample(batch_size=4)
    assert calls == [6]  # one read of the 6 steps' verdicts
    calls.clear()
    tree = TreeCollector(sampler, None, reward_fn=lambda x: x[..., 0], branch_factor=2,
                         scheduler=FixedScheduler([1, 3], 6), groups_per_batch=2, max_batch=3, seed=0)
    tree.expand(None, [1, 3])
    assert len(calls) == 1 and calls[0] > 6  # max_batch chunks observed separately, read once


def test_scalar_times_give_the_tensor_moments():
    x, v = torch.randn(5, 2), torch.randn(5, 2)
    for kernel in (FlowSDE(0.7), EulerODE()):
        for t, t_next in ((1.0, 0.75), (0.5, 0.25), (0.1, 0.0)):
            scalar_mean, scalar_std = kernel.moments(x, t, t_next, v)
            mean, std = kernel.moments(x, torch.full((5,), t), torch.full((5,), t_next), v)
            torch.testing.assert_close(scalar_mean, mean)
            torch.testing.assert_close(scalar_std.expand_as(std), std)
    with pytest.raises(ValueError, match="t_next must be < t"):
        FlowSDE(0.7).moments(x, 0.5, 0.5, v)


def test_the_grid_floats_follow_the_times_buffer():
    sampler = _sampler(cond_dim=0, num_steps=2)
    assert sampler._grid_values() == [1.0, 0.5, 0.0]
    sampler.load_state_dict({**sampler.state_dict(), "times": torch.tensor([1.0, 0.25, 0.0])})
    assert sampler._grid_values() == [1.0, 0.25, 0.0]  # an in-place load refreshes the cache
    assert sampler.double()._grid_values() == [1.0, 0.25, 0.0] and sampler.times.dtype == torch.float64


def test_a_shared_time_is_embedded_once_with_the_same_values():
    t = torch.tensor(0.37)
    shared = sinusoidal_time_embedding(t.expand(6), 8)
    assert shared.stride(0) == 0
    assert torch.equal(shared, sinusoidal_time_embedding(torch.full((6,), 0.37), 8))
    net = MLPVelocity(2, hidden=8)
    x = torch.randn(6, 2)
    assert torch.equal(net(x, t.expand(6)), net(x, torch.full((6,), 0.37)))
    with torch.inference_mode():  # the cached frequencies are made outside inference mode
        sinusoidal_time_embedding(torch.rand(3), 12)
    times = torch.rand(3, requires_grad=True)
    sinusoidal_time_embedding(times, 12).sum().backward()
    assert times.grad is not None
