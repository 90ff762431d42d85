"""Sampling refuses bad input where it is received, runs in the parameters' dtype, records its
log-density reduction, and the tree collector resumes bitwise from its state_dict (issue 10)."""

import math

import pytest
import torch

from torchrl_tmpo.collectors import (
    BranchScheduler,
    CoarseToFineScheduler,
    FixedScheduler,
    IndependentGroupCollector,
    SlidingWindowScheduler,
    TreeCollector,
    tree_nfe,
)
from torchrl_tmpo.data import LOG_PROB_REDUCTION_CODES, TrajectoryGroupKeys
from torchrl_tmpo.modules import (
    DDIM,
    EulerODE,
    FlowNoise,
    FlowSampler,
    FlowSDE,
    MLPVelocity,
    NoiseHead,
    OutcomeDensityFlow,
    vp_alpha_bar,
)

from conftest import NaNBelow  # noqa: E402

# t = 1e-7 -> 1e-8: in float32 alpha_bar rounds to 1 at both times, so DDIM's variance is 0 / 0.
NEAR_ZERO_GRID = torch.tensor([1.0, 0.5, 1e-7, 1e-8, 0.0])


def _ddim_sampler(stochastic_steps=(0, 2), seed=0):
    torch.manual_seed(seed)
    return FlowSampler(MLPVelocity(2, hidden=16), DDIM(1.0), solver=DDIM(0.0), event_shape=(2,), num_steps=4,
                       grid=NEAR_ZERO_GRID, stochastic_steps=list(stochastic_steps))


def _flow_sampler(num_steps=6, kernel="flow_sde", seed=0, **kwargs):
    torch.manual_seed(seed)
    if kernel == "flow_sde":
        transition, solver, steps = FlowSDE(0.7), EulerODE(), None
    elif kernel == "flow_noise":
        transition, solver, steps = FlowNoise(NoiseHead((2,), hidden=8), 0.05, 0.5), EulerODE(), None
    else:  # DDIM's last step (to alpha_bar = 1) has zero variance: keep it deterministic
        transition, solver, steps = DDIM(1.0), DDIM(0.0), list(range(num_steps - 1))
    return FlowSampler(MLPVelocity(2, hidden=16), transition, solver=solver, stochastic_steps=steps,
                       event_shape=(2,), num_steps=num_steps, **kwargs)


def _tree(sampler, levels, *, scheduler=None, **kwargs):
    kwargs.setdefault("groups_per_batch", 2)
    return TreeCollector(sampler, kwargs.pop("contexts", None), reward_fn=lambda x: -x.norm(dim=-1),
                         branch_factor=kwargs.pop("branch_factor", 2),
                         scheduler=scheduler or FixedScheduler(levels, sampler.num_steps), **kwargs)


# ---------------------------------------------------------------- 6: non-finite moments


def test_premise_float32_alpha_bar_rounds_to_one_near_zero():
    assert vp_alpha_bar(torch.tensor([1e-7, 1e-8])).tolist() == [1.0, 1.0]
    assert (vp_alpha_bar(torch.tensor([1e-7, 1e-8], dtype=torch.float64)) < 1).all()


def test_flow_sampler_refuses_a_nan_std_and_prints_the_times_exactly():
    sampler = _ddim_sampler()
    with pytest.raises(ValueError) as error:
        sampler.sample(batch_size=3, generator=torch.Generator().manual_seed(0))
    message = str(error.value)
    assert "step 2" in message and "non-finite std (nan)" in message and "DDIM" in message
    # float32(1e-7) and float32(1e-8) to 9 significant digits, not "0.0000 -> 0.0000"
    assert "t=1.00000001e-07 -> 9.99999994e-09" in message


def test_tree_collector_refuses_a_nan_std_at_a_branch_level():
    collector = _tree(_ddim_sampler(), [0, 2], seed=0)
    with pytest.raises(ValueError, match=r"step 2 \(t=1.00000001e-07 -> 9.99999994e-09\) has a non-finite std"):
        next(iter(collector))
    assert collector.iteration == 0  # the failed batch is not counted


def test_tree_collector_refuses_a_zero_std_at_a_branch_level():
    sampler = _flow_sampler(num_steps=4, kernel="ddim")  # step 3 ends at alpha_bar = 1: std 0
    with pytest.raises(ValueError, match=r"step 3 \(t=0.25 -> 0\) has a zero std under DDIM"):
        _tree(sampler, [1, 3], seed=0).expand(None, [1, 3], num_groups=2)


@pytest.mark.parametrize("stochastic_steps, kernel_name", [([0], "EulerODE"), ([0, 4], "FlowSDE")])
def test_a_non_finite_mean_is_refused_at_its_step(stochastic_steps, kernel_name):
    torch.manual_seed(0)
    sampler = FlowSampler(NaNBelow(0.3), FlowSDE(0.7), event_shape=(2,), num_steps=5, stochastic_steps=stochastic_steps)
    # times 1, 0.8, 0.6, 0.4, 0.2, 0: the first t below 0.3 is step 4 (t = 0.2)
    expected = rf"step 4 \(t=0.200000003 -> 0\) has a non-finite mean \(nan\) under {kernel_name}"
    with pytest.raises(ValueError, match=expected):
        sampler.sample(batch_size=2)
    with pytest.raises(ValueError, match=expected):  # the tree branches at the same steps
        _tree(sampler, stochastic_steps, seed=0).expand(None, stochastic_steps, num_groups=2)


def test_deterministic_ddim_near_zero_stays_finite_and_matches_the_closed_form():
    """eta = 0 needs no variance: the float32 step agrees with the float64 closed form."""
    generator = torch.Generator().manual_seed(0)
    x, eps = torch.randn(8, 2, generator=generator), torch.randn(8, 2, generator=generator)
    t, t_next = torch.full((8,), 1e-7), torch.full((8,), 1e-8)
    mean, std = DDIM(0.0).moments(x, t, t_next, eps)
    assert torch.isfinite(mean).all() and (std == 0).all()

    def alpha_bar(time):  # the VP schedule, computed independently in double precision
        return math.exp(-(0.1 * time + 0.5 * 19.9 * time**2))

    a, a_next = alpha_bar(1e-7), alpha_bar(1e-8)
    x64, eps64 = x.double(), eps.double()
    x0 = (x64 - math.sqrt(1 - a) * eps64) / math.sqrt(a)
    expected = math.sqrt(a_next) * x0 + math.sqrt(1 - a_next) * eps64
    # float32 rounds alpha_bar to 1 at both times, dropping the eps terms of size
    # sqrt(1 - a) - sqrt(1 - a') ~ 6.8e-5: that round-off, and nothing more, separates the two.
    assert ((mean.double() - expected).abs() <= 7e-5 * eps64.abs() + 1e-6).all()


def test_the_same_near_zero_step_samples_in_float64_with_the_closed_form_std():
    sampler = _ddim_sampler().double()
    x, transitions = sampler.sample(batch_size=4, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(x).all() and torch.isfinite(transitions["log_prob"]).all()
    _, std = sampler.transition_moments(transitions)
    t, t_next = float(sampler.times[2]), float(sampler.times[3])

    def one_minus_alpha_bar(time):  # 1 - exp(-s) without cancellation
        return -math.expm1(-(0.1 * time + 0.5 * 19.9 * time**2))

    a_over_a_next = math.exp(-(0.1 * (t - t_next) + 0.5 * 19.9 * (t**2 - t_next**2)))
    expected = math.sqrt(one_minus_alpha_bar(t_next) / one_minus_alpha_bar(t) * (1 - a_over_a_next))
    torch.testing.assert_close(std[:, 1], torch.full((4, 2), expected, dtype=torch.float64), rtol=1e-6, atol=0)
    assert torch.equal(sampler.log_prob(transitions), transitions["log_prob"])


# ---------------------------------------------------------------- 7: dtype and device


@pytest.mark.parametrize("kernel", ["flow_sde", "flow_noise", "ddim"])
def test_a_double_sampler_samples_and_scores_in_float64(kernel):
    sampler = _flow_sampler(kernel=kernel).double()
    x, transitions = sampler.sample(batch_size=16, generator=torch.Generator().manual_seed(1))
    assert sampler.times.dtype == torch.float64 and x.dtype == torch.float64
    for key in ("x", "x_next", "t", "t_next", "log_prob"):
        assert transitions[key].dtype == torch.float64, key
    mean, std = sampler.transition_moments(transitions)
    expected = torch.distributions.Normal(mean, std).log_prob(transitions["x_next"]).sum(-1)
    torch.testing.assert_close(transitions["log_prob"], expected, rtol=1e-12, atol=1e-12)
    assert torch.equal(sampler.log_prob(transitions), transitions["log_prob"])


def test_noise_is_drawn_in_the_times_dtype():
    sampler = _flow_sampler().double()
    _, transitions = sampler.sample(batch_size=5, generator=torch.Generator().manual_seed(3))
    expected = torch.randn(5, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    assert torch.equal(transitions["x"][:, 0], expected)  # step 0 starts from the initial noise


def test_tree_collector_draws_root_and_child_noise_in_float64():
    sampler = _flow_sampler().double()
    td = _tree(sampler, [1, 3], seed=0).expand(None, [1, 3], num_groups=2)
    expected_root = torch.randn(2, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.equal(td["root_noise"], expected_root)
    transitions = td["transitions"]
    assert transitions["x_next"].dtype == torch.float64 and td["trajectories", "sample"].dtype == torch.float64
    mean, std = sampler.transition_moments(transitions)
    expected = torch.distributions.Normal(mean, std).log_prob(transitions["x_next"]).sum(-1)
    torch.testing.assert_close(transitions["log_prob"], expected, rtol=1e-12, atol=1e-12)


def test_outcome_density_flow_samples_in_float64():
    torch.manual_seed(0)
    policy = OutcomeDensityFlow(MLPVelocity(2, hidden=8), event_dim=2, num_steps=4).double()
    x, transitions = policy.sample(batch_size=3, generator=torch.Generator().manual_seed(0))
    assert x.dtype == torch.float64
    assert torch.equal(policy.log_prob(transitions), transitions["log_prob"])


def test_a_float64_grid_that_collapses_in_float32_is_refused():
    grid = torch.tensor([1.0, 0.5 + 1e-12, 0.5, 0.0], dtype=torch.float64)
    assert (grid[1:] < grid[:-1]).all()  # strictly decreasing before the cast
    collapsed = r"strictly decreasing times after the cast to float32, got \[1, 0.5, 0.5, 0\]"
    with pytest.raises(ValueError, match=collapsed):
        FlowSampler(MLPVelocity(2), FlowSDE(0.7), event_shape=(2,), num_steps=3, grid=grid)
    with pytest.raises(ValueError, match=r"finite, strictly decreasing .* got \[1, nan, 0\]"):
        FlowSampler(MLPVelocity(2), FlowSDE(0.7), event_shape=(2,), num_steps=2,
                    grid=torch.tensor([1.0, float("nan"), 0.0]))
    with pytest.raises(ValueError, match=r"grid must hold num_steps \+ 1 = 4 times .* got shape \(3,\)"):
        FlowSampler(MLPVelocity(2), FlowSDE(0.7), event_shape=(2,), num_steps=3, grid=torch.tensor([1.0, 0.5, 0.0]))
    sampler = FlowSampler(MLPVelocity(2), FlowSDE(0.7), event_shape=(2,), num_steps=2,
                          grid=torch.tensor([1.0, 0.5, 0.0], dtype=torch.float64))
    assert sampler.times.dtype == torch.float32 and sampler.times.tolist() == [1.0, 0.5, 0.0]


def test_given_noise_of_another_dtype_is_refused_naming_it():
    sampler = _flow_sampler().double()
    with pytest.raises(TypeError, match=r"noise has dtype torch.float32 on cpu, but the sampler runs in torch.float64"):
        sampler.sample(batch_size=2, noise=torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"step_noise\[1\] has shape \(2, 3\), expected \(2, 2\)"):
        sampler.sample(batch_size=2, step_noise=[torch.zeros(2, 2, dtype=torch.float64),
                                                 torch.zeros(2, 3, dtype=torch.float64)] + [None] * 4)


# ---------------------------------------------------------------- 8: recorded reduction


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_flow_sampler_records_its_reduction_code(reduction):
    sampler = _flow_sampler(reduction=reduction)
    _, transitions = sampler.sample(batch_size=4, generator=torch.Generator().manual_seed(0))
    key = TrajectoryGroupKeys().sample_log_prob_reduction
    code = transitions[key]
    assert code.dtype == torch.int8 and code.shape == transitions["log_prob"].shape
    assert (code == LOG_PROB_REDUCTION_CODES[reduction]).all()
    # the code tells the truth about the recorded value
    mean, std = sampler.transition_moments(transitions)
    elementwise = torch.distributions.Normal(mean, std).log_prob(transitions["x_next"])
    expected = elementwise.sum(-1) if reduction == "sum" else elementwise.mean(-1)
    torch.testing.assert_close(transitions["log_prob"], expected, atol=1e-5, rtol=1e-5)
    groups = next(iter(IndependentGroupCollector(sampler, lambda x: x[..., 0], groups_per_batch=2, group_size=3)))
    assert (groups["transitions", key] == LOG_PROB_REDUCTION_CODES[reduction]).all()


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_tree_collector_records_the_policy_reduction_code(reduction):
    sampler = _flow_sampler(reduction=reduction)
    td = next(iter(_tree(sampler, [0, 2], seed=0)))
    transitions = td["transitions"]
    assert transitions["log_prob_reduction"].dtype == torch.int8
    assert transitions["log_prob_reduction"].shape == transitions["log_prob"].shape == (2, 2 + 4)
    assert (transitions["log_prob_reduction"] == LOG_PROB_REDUCTION_CODES[reduction]).all()
    mean, std = sampler.transition_moments(transitions)
    elementwise = torch.distributions.Normal(mean, std).log_prob(transitions["x_next"])
    expected = elementwise.sum(-1) if reduction == "sum" else elementwise.mean(-1)
    torch.testing.assert_close(transitions["log_prob"], expected, atol=1e-5, rtol=1e-5)


def test_outcome_density_flow_records_the_sum_code():
    torch.manual_seed(0)
    policy = OutcomeDensityFlow(MLPVelocity(2, hidden=8), event_dim=2, num_steps=4)
    _, transitions = policy.sample(batch_size=3, generator=torch.Generator().manual_seed(0))
    code = transitions["log_prob_reduction"]
    assert code.dtype == torch.int8 and code.shape == transitions["log_prob"].shape == (3, 1)
    assert (code == LOG_PROB_REDUCTION_CODES["sum"]).all()
    torch.testing.assert_close(policy.log_prob(transitions, reduction="sum"), transitions["log_prob"])


def test_unknown_reduction_is_refused_at_construction():
    with pytest.raises(ValueError, match=r"reduction must be one of \('sum', 'mean'\), got 'max'\."):
        FlowSampler(MLPVelocity(2), FlowSDE(0.7), event_shape=(2,), reduction="max")


# ---------------------------------------------------------------- 13: TreeCollector state


def _resumable(*, seed=None, generator=None, scheduler="coarse_to_fine"):
    if scheduler == "coarse_to_fine":
        schedule = CoarseToFineScheduler(num_steps=8, num_levels=2, seed=11)
    else:
        schedule = SlidingWindowScheduler(num_steps=8, num_levels=2, shift=1, every=1)
    contexts = torch.arange(12.0).reshape(6, 2)  # 6 contexts, 3 per batch: the order is random
    with torch.random.fork_rng():  # the same weights every time, leaving the global RNG alone
        torch.manual_seed(0)
        sampler = FlowSampler(MLPVelocity(2, hidden=16, cond_dim=2), FlowSDE(0.7), event_shape=(2,), num_steps=8)
    return TreeCollector(sampler, contexts, reward_fn=lambda x: -x.norm(dim=-1), branch_factor=2,
                         scheduler=schedule, groups_per_batch=3, total_groups=9, seed=seed,
                         generator=generator)


def _assert_bitwise_equal(actual, expected):
    assert set(actual.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        assert torch.equal(actual[key], expected[key]), key


@pytest.mark.parametrize("source", ["seed", "generator"])
@pytest.mark.parametrize("scheduler", ["coarse_to_fine", "sliding_window"])
def test_restored_collector_continues_bitwise_like_an_uninterrupted_run(tmp_path, source, scheduler):
    def make(seed):
        if source == "seed":
            return _resumable(seed=seed, scheduler=scheduler)
        return _resumable(generator=torch.Generator().manual_seed(seed), scheduler=scheduler)

    uninterrupted = list(make(5))
    assert len(uninterrupted) == 3
    interrupted = make(5)
    first = next(iter(interrupted))
    _assert_bitwise_equal(first, uninterrupted[0])
    torch.save(interrupted.state_dict(), tmp_path / "collector.pt")
    restored = make(99)  # another seed: the loaded state must override it
    restored.load_state_dict(torch.load(tmp_path / "collector.pt", weights_only=True))
    assert restored.iteration == 1
    resumed = list(restored)
    assert len(resumed) == 2  # iterations 1 and 2, not a restart from 0
    _assert_bitwise_equal(resumed[0], uninterrupted[1])
    _assert_bitwise_equal(resumed[1], uninterrupted[2])
    assert restored.iteration == 3 and list(restored) == []


def test_sliding_window_levels_follow_the_restored_iteration():
    collector = _resumable(seed=0, scheduler="sliding_window")
    collector.load_state_dict({**collector.state_dict(), "iteration": 2})
    td = next(iter(collector))
    assert td["branch_levels"][0].tolist() == [2, 3]  # the window of iteration 2 (shift 1 every 1)


def test_seed_set_seed_and_the_global_rng_make_collectors_reproducible():
    first, second = _resumable(seed=3), _resumable(seed=3)
    _assert_bitwise_equal(next(iter(first)), next(iter(second)))
    first.set_seed(3)  # restarts the noise stream, as a fresh collector with seed=3 would
    contexts = first.contexts[:2]
    expected = _resumable(seed=3).expand(contexts, [1, 4])
    _assert_bitwise_equal(first.expand(contexts, [1, 4]), expected)
    assert not torch.equal(_resumable(seed=4).expand(contexts, [1, 4])["root_noise"], expected["root_noise"])
    torch.manual_seed(7)
    unseeded_a = _resumable()
    torch.manual_seed(7)
    unseeded_b = _resumable()
    unseeded = unseeded_a.expand(contexts, [2])
    _assert_bitwise_equal(unseeded, unseeded_b.expand(contexts, [2]))
    torch.manual_seed(8)
    assert not torch.equal(_resumable().expand(contexts, [2])["root_noise"], unseeded["root_noise"])


def test_bad_collector_state_and_seed_arguments_are_refused():
    with pytest.raises(ValueError, match="either generator= or seed="):
        _resumable(seed=1, generator=torch.Generator())
    with pytest.raises(TypeError, match=r"seed must be an integer, got 1.5"):
        _resumable(seed=1.5)
    collector = _resumable(seed=0)
    state = collector.state_dict()
    assert set(state) == {"iteration", "generator", "scheduler"}
    with pytest.raises(KeyError, match=r"missing \['generator'\]"):
        collector.load_state_dict({"iteration": 0, "scheduler": {}})
    with pytest.raises(ValueError, match=r'state\["iteration"\]=4 exceeds the 3 batches of this collector'):
        collector.load_state_dict({**state, "iteration": 4})


# ---------------------------------------------------------------- smaller: arguments


@pytest.mark.parametrize("value, error, pattern", [
    (2.5, TypeError, r"branch_factor must be an integer, got 2.5 \(float\)"),
    (True, TypeError, r"branch_factor must be an integer, got True \(bool\)"),
    (1, ValueError, r"branch_factor must be an integer >= 2 \(K = b\^levels\), got 1"),
])
def test_bad_branch_factor_is_refused_at_construction(value, error, pattern):
    with pytest.raises(error, match=pattern):
        _tree(_flow_sampler(), [1], branch_factor=value)
    with pytest.raises(error, match=pattern):
        tree_nfe(6, [1], value)


@pytest.mark.parametrize("name, value, error", [
    ("max_batch", 2.0, TypeError), ("max_batch", 0, ValueError),
    ("groups_per_batch", 1.5, TypeError), ("total_groups", 0, ValueError),
])
def test_bad_collector_sizes_are_refused_naming_the_argument(name, value, error):
    with pytest.raises(error, match=rf"{name} must be .*{value!r}"):
        _tree(_flow_sampler(), [1], **{name: value})


def test_repeated_or_bad_branch_levels_are_refused_not_merged():
    with pytest.raises(ValueError, match=r"FixedScheduler levels must be distinct, got \[1, 1, 3\]"):
        FixedScheduler([1, 1, 3], num_steps=6)
    with pytest.raises(TypeError, match=r"FixedScheduler levels must be integers, got \[1.0\]"):
        FixedScheduler([1.0], num_steps=6)
    with pytest.raises(ValueError, match=r"FixedScheduler levels must be non-empty"):
        FixedScheduler([], num_steps=6)
    with pytest.raises(ValueError, match=r"branch_levels must be distinct, got \[2, 2\]"):
        tree_nfe(6, [2, 2], 3)
    with pytest.raises(ValueError, match=r"branch_levels must be distinct, got \[1, 1\]"):
        _tree(_flow_sampler(), [1], seed=0).expand(None, [1, 1], num_groups=2)
    with pytest.raises(ValueError, match=r"branch_levels must lie in \[0, 6\), got \[6\]"):
        _tree(_flow_sampler(), [1], seed=0).expand(None, [6], num_groups=2)
    # unsorted distinct levels are fine: the same tree as the sorted ones
    unsorted = _tree(_flow_sampler(), [1], seed=0).expand(None, [3, 1], num_groups=2)
    _assert_bitwise_equal(unsorted, _tree(_flow_sampler(), [1], seed=0).expand(None, [1, 3], num_groups=2))
    assert tree_nfe(6, [3, 1], 2) == tree_nfe(6, [1, 3], 2) == 1 + 1 + 2 + 2 + 4 + 4


class ScriptedScheduler(BranchScheduler):
    """Returns whatever it is told to, bypassing the contract."""

    def __init__(self, answer):
        super().__init__(num_steps=6, num_levels=1)
        self.answer = answer

    def __call__(self, progress=0.0, iteration=0):
        return self.answer


@pytest.mark.parametrize("answer, error, pattern", [
    ([1.5, 3], TypeError,
     r"branch levels returned by ScriptedScheduler at iteration 0 must be integers, got \[1.5, 3\]"),
    ([2, 2], ValueError, r"branch levels returned by ScriptedScheduler at iteration 0 must be distinct, got \[2, 2\]"),
    ([7], ValueError, r"branch levels returned by ScriptedScheduler at iteration 0 must lie in \[0, 6\), got \[7\]"),
    ([], ValueError, r"branch levels returned by ScriptedScheduler at iteration 0 must be non-empty"),
    ([True], TypeError, r"ScriptedScheduler at iteration 0 must be integers, got \[True\]"),
])
def test_tree_collector_checks_each_scheduler_answer(answer, error, pattern):
    collector = _tree(_flow_sampler(), None, scheduler=ScriptedScheduler(answer), seed=0)
    with pytest.raises(error, match=pattern):
        next(iter(collector))


def test_a_scheduler_answering_a_tensor_is_accepted():
    collector = _tree(_flow_sampler(), None, scheduler=ScriptedScheduler(torch.tensor([4, 1])), seed=0)
    assert next(iter(collector))["branch_levels"][0].tolist() == [1, 4]


@pytest.mark.parametrize("concentration", [0.0, -1.0, float("nan"), float("inf")])
def test_coarse_to_fine_refuses_a_bad_concentration(concentration):
    with pytest.raises(ValueError, match=rf"concentration must be finite and > 0, got {concentration!r}"):
        CoarseToFineScheduler(num_steps=10, num_levels=2, concentration=concentration)


def test_coarse_to_fine_refuses_a_mean_outside_the_unit_interval():
    with pytest.raises(ValueError, match=r"mean_end .* must lie in \[0, 1\], got 1.5"):
        CoarseToFineScheduler(num_steps=10, num_levels=2, mean_end=1.5)


@pytest.mark.parametrize("kwargs, error, pattern", [
    ({"every": 0}, ValueError, r"every must be an integer >= 1, got 0"),
    ({"every": 1.5}, TypeError, r"every must be an integer, got 1.5"),
    ({"shift": -1}, ValueError, r"shift must be an integer >= 0, got -1"),
    ({"shift": 0.5}, TypeError, r"shift must be an integer, got 0.5"),
])
def test_sliding_window_refuses_bad_every_and_shift(kwargs, error, pattern):
    with pytest.raises(error, match=pattern):
        SlidingWindowScheduler(num_steps=6, num_levels=2, **kwargs)


@pytest.mark.parametrize("kwargs, error, pattern", [
    ({"num_steps": 0}, ValueError, r"num_steps must be an integer >= 1, got 0"),
    ({"num_steps": 2.5}, TypeError, r"num_steps must be an integer, got 2.5"),
    ({"num_steps": True}, TypeError, r"num_steps must be an integer, got True"),
    ({"num_steps": 6, "stochastic_steps": [1, 1]}, ValueError, r"stochastic_steps must be distinct, got \[1, 1\]"),
    ({"num_steps": 6, "stochastic_steps": [0.5]}, TypeError, r"stochastic_steps\[0\] must be an integer, got 0.5"),
    ({"num_steps": 6, "stochastic_steps": [6]}, ValueError, r"stochastic_steps must lie in \[0, 6\), got \[6\]"),
])
def test_flow_sampler_refuses_bad_steps(kwargs, error, pattern):
    with pytest.raises(error, match=pattern):
        FlowSampler(MLPVelocity(2), FlowSDE(0.7), event_shape=(2,), **kwargs)


@pytest.mark.parametrize("eta", [-0.5, float("nan"), float("inf")])
def test_ddim_refuses_a_negative_or_non_finite_eta(eta):
    with pytest.raises(ValueError, match=rf"eta must be a finite number >= 0, got {eta!r}\."):
        DDIM(eta)


def test_scheduler_sizes_must_be_integers():
    with pytest.raises(TypeError, match=r"num_levels must be an integer, got 2.0"):
        CoarseToFineScheduler(num_steps=10, num_levels=2.0)
    with pytest.raises(TypeError, match=r"num_steps must be an integer, got 10.0"):
        FixedScheduler([1], num_steps=10.0)
