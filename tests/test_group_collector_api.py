"""One collector API: TreeCollector, IndependentGroupCollector and GroupedCollector count, seed and
checkpoint the same way (issue 20), and their old argument names still work for one release."""

import warnings

import pytest
import torch

from torchrl_tmpo.collectors import FixedScheduler, GroupedCollector, IndependentGroupCollector, TreeCollector
from torchrl_tmpo.collectors.grouped_collector import WORKER_SEED_STRIDE
from torchrl_tmpo.envs import WallDetourEnv
from torchrl_tmpo.modules import FlowSampler, FlowSDE, MLPVelocity

from conftest import make_chunk_policy  # noqa: E402

KINDS = ["tree", "independent", "grouped"]
API = ("groups_per_batch", "total_groups", "iteration", "frames", "keys", "set_seed", "state_dict",
       "load_state_dict", "set_keys", "shutdown", "__len__", "__iter__")


def _sampler():
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return FlowSampler(MLPVelocity(2, hidden=8, cond_dim=1), FlowSDE(0.7), event_shape=(2,), num_steps=3)


def _collector(kind, *, seed=3, **sizes):
    """A collector of each kind; ``sizes`` default to groups_per_batch=2, total_groups=6."""
    if not sizes:
        sizes = {"groups_per_batch": 2, "total_groups": 6}
    contexts = torch.arange(4.0).reshape(4, 1)
    if kind == "tree":
        return TreeCollector(_sampler(), contexts, reward_fn=lambda x: x[..., 0], branch_factor=2,
                             scheduler=FixedScheduler([0, 2], 3), seed=seed, **sizes)
    if kind == "independent":
        return IndependentGroupCollector(_sampler(), lambda x: x[..., 0], group_size=3, contexts=contexts,
                                         seed=seed, **sizes)
    return GroupedCollector(WallDetourEnv(4, max_steps=4), make_chunk_policy(2, 2, seed=seed), group_size=2,
                            max_steps=4, seed=seed, **sizes)


def _collect(collector):
    batches = [batch.clone() for batch in collector]
    collector.shutdown()
    return batches


def _assert_bitwise_equal(actual, expected):
    assert set(actual.keys(True, True)) == set(expected.keys(True, True))
    for key in expected.keys(True, True):
        assert torch.equal(actual[key], expected[key]), key


@pytest.mark.parametrize("kind", KINDS)
def test_every_group_collector_has_the_same_api_and_counts_groups_and_batches(kind):
    collector = _collector(kind)
    missing = [name for name in API if not hasattr(collector, name)]
    assert missing == []
    assert (collector.groups_per_batch, collector.total_groups, len(collector)) == (2, 6, 3)
    assert (collector.iteration, collector.frames) == (0, 0)
    batches = _collect(collector)
    assert len(batches) == 3 and all(batch.batch_size == (2,) for batch in batches)
    assert (collector.iteration, collector.frames) == (3, 6)


@pytest.mark.parametrize("kind", KINDS)
def test_set_seed_returns_the_next_free_seed(kind):
    collector = _collector(kind)
    expected = 7 + (WORKER_SEED_STRIDE if kind == "grouped" else 1)
    assert collector.set_seed(7) == expected and type(collector.set_seed(7)) is int
    with pytest.raises(TypeError, match=r"seed must be an integer, got 1.5 \(float\)"):
        collector.set_seed(1.5)
    collector.shutdown()


def test_state_dicts_share_their_top_level_layout():
    states = {}
    for kind in KINDS:
        collector = _collector(kind)
        next(iter(collector))
        states[kind] = collector.state_dict()
        collector.shutdown()
    for kind, state in states.items():
        assert state["iteration"] == 1, kind  # batches yielded, at the top level of every state
        assert state["generator"].dtype == torch.uint8, kind  # the noise generator's state
    # Beyond the shared entries, each adds its own: the tree its scheduler, the grouped collector
    # its base seed beside TorchRL's own entries.
    assert set(states["independent"]) == {"iteration", "generator"}
    assert set(states["tree"]) == {"iteration", "generator", "scheduler"}
    assert {"iteration", "generator", "base_seed", "frames", "iter"} <= set(states["grouped"])


@pytest.mark.parametrize("kind", KINDS)
def test_load_state_dict_resumes_exactly(kind):
    expected = _collect(_collector(kind))
    interrupted = _collector(kind)
    next(iter(interrupted))
    state = interrupted.state_dict()
    interrupted.shutdown()
    resumed = _collector(kind, seed=99)  # another seed: the state must override it
    resumed.load_state_dict(state)
    assert resumed.iteration == 1
    rest = _collect(resumed)
    assert len(rest) == 2 and resumed.iteration == 3
    for actual, wanted in zip(rest, expected[1:]):
        _assert_bitwise_equal(actual, wanted)


# ----------------------------------------------------------------------------- deprecated names

OLD_NAMES = {
    "tree": ({"contexts_per_batch": 2, "total_iterations": 3}, ("contexts_per_batch", "total_iterations")),
    "independent": ({"num_groups": 2, "total_iterations": 3}, ("num_groups", "total_iterations")),
    "grouped": ({"num_groups": 2, "total_groups": 6}, ("num_groups",)),
}


@pytest.mark.parametrize("kind", KINDS)
def test_the_old_argument_names_warn_and_give_bitwise_the_same_batches(kind):
    old_kwargs, names = OLD_NAMES[kind]
    with pytest.warns(DeprecationWarning) as caught:
        old = _collector(kind, **old_kwargs)
    messages = [str(warning.message) for warning in caught if warning.category is DeprecationWarning]
    for name in names:
        new = "total_groups" if name == "total_iterations" else "groups_per_batch"
        assert any(f"({name}=...) is deprecated: pass {new}= instead" in message for message in messages), messages
    assert (old.groups_per_batch, old.total_groups, len(old)) == (2, 6, 3)
    for actual, wanted in zip(_collect(old), _collect(_collector(kind)), strict=True):
        _assert_bitwise_equal(actual, wanted)


@pytest.mark.parametrize("kind, attribute", [("tree", "contexts_per_batch"), ("independent", "num_groups"),
                                             ("grouped", "num_groups"), ("tree", "total_iterations"),
                                             ("independent", "total_iterations")])
def test_the_old_attribute_names_warn_and_read_the_new_ones(kind, attribute):
    collector = _collector(kind)
    with pytest.warns(DeprecationWarning, match=rf"{attribute} is deprecated: use"):
        value = getattr(collector, attribute)
    assert value == (len(collector) if attribute == "total_iterations" else collector.groups_per_batch)
    collector.shutdown()


@pytest.mark.parametrize("kind, old", [("tree", "contexts_per_batch"), ("independent", "num_groups"),
                                       ("grouped", "num_groups")])
def test_a_size_passed_by_both_names_is_refused(kind, old):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        with pytest.raises(TypeError, match=rf"got both groups_per_batch= and {old}=, its deprecated name"):
            _collector(kind, groups_per_batch=2, total_groups=6, **{old: 2})


@pytest.mark.parametrize("kind", ["tree", "independent"])
def test_total_iterations_and_total_groups_together_are_refused(kind):
    with pytest.raises(TypeError, match="got both total_groups= and total_iterations="):
        _collector(kind, groups_per_batch=2, total_groups=6, total_iterations=3)


@pytest.mark.parametrize("kind", ["tree", "independent"])
def test_a_bad_deprecated_size_is_named_as_passed(kind):
    old = "contexts_per_batch" if kind == "tree" else "num_groups"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        with pytest.raises(TypeError, match=rf"{old} must be an integer or None, got 1.5 \(float\)"):
            _collector(kind, **{old: 1.5})
        with pytest.raises(ValueError, match=r"total_iterations must be an integer >= 1, got 0\."):
            _collector(kind, groups_per_batch=2, total_iterations=0)


def test_one_batch_is_the_default_of_the_sampling_collectors():
    for kind in ("tree", "independent"):
        collector = _collector(kind, groups_per_batch=2)
        assert collector.total_groups == 2 and len(collector) == 1
    grouped = _collector("grouped", groups_per_batch=2)  # a TorchRL collector: endless by default
    assert grouped.total_groups == -1
    grouped.shutdown()
