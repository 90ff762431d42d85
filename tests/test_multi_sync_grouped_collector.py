"""MultiSyncGroupedCollector: group counts across workers, on-policy batches, exact resume, bad input."""

import functools

import pytest
import torch
from torchrl.envs import GymEnv

from torchrl_tmpo import FlowGRPOLoss
from torchrl_tmpo.collectors import GroupedCollector, MultiSyncGroupedCollector
from torchrl_tmpo.envs import grouped_env
from conftest import make_chunk_policy  # noqa: E402

GROUPS_PER_WORKER, SLOTS, MAX_STEPS = 1, 2, 4
# One worker's env: GROUPS_PER_WORKER x SLOTS Pendulum slots (picklable: importable callables only).
WORKER_ENV = functools.partial(grouped_env, functools.partial(GymEnv, "Pendulum-v1"),
                               num_groups=GROUPS_PER_WORKER, group_size=SLOTS)


def _collector(policy, total_groups=6, **kwargs):
    return MultiSyncGroupedCollector(WORKER_ENV, policy, num_workers=2, groups_per_batch=2 * GROUPS_PER_WORKER,
                                     group_size=SLOTS, max_steps=MAX_STEPS, total_groups=total_groups, seed=3,
                                     **kwargs)


def test_yields_total_groups_over_groups_per_batch_batches_of_whole_groups():
    collector = _collector(make_chunk_policy(3), total_groups=6)
    try:
        assert (collector.groups_per_batch, collector.total_groups, len(collector)) == (2, 6, 3)
        batches = [batch.clone() for batch in collector]
        counts = collector.iteration, collector.frames
    finally:
        collector.shutdown()
    assert counts == (3, 6)  # batches and groups yielded, as every group collector counts them
    assert len(batches) == 3 and all(batch.batch_size == (2,) for batch in batches)
    for batch in batches:
        first = batch["transitions", "cond", "observation"].reshape(2, SLOTS, -1, 3)[:, :, 0]
        assert torch.equal(first[:, 0], first[:, 1])  # both slots of a group share their reset
    starts = torch.cat([b["transitions", "cond", "observation"].reshape(2, SLOTS, -1, 3)[:, 0, 0] for b in batches])
    assert len({tuple(row.tolist()) for row in starts}) == 6  # no group collected twice


def test_batches_are_collected_by_the_weights_of_the_latest_update():
    policy = make_chunk_policy(3)
    loss = FlowGRPOLoss(policy)
    optimizer = torch.optim.SGD(loss.parameters(), lr=0.5)
    collector = _collector(policy, total_groups=6)
    try:
        ratios = []
        for batch in collector:
            # Rescored by the main process's current weights: exactly 1 only if the workers
            # sampled with these weights, i.e. they were synced after the previous update.
            ratios.append(loss(batch)["ratio_mean"].item())
            optimizer.zero_grad()
            loss(batch)["loss_objective"].backward()
            optimizer.step()
    finally:
        collector.shutdown()
    assert len(ratios) == 3 and ratios == pytest.approx([1.0, 1.0, 1.0], abs=1e-5)


def test_a_run_resumed_from_its_state_dict_continues_with_the_same_batches():
    # The uninterrupted run saves its state after the first batch and goes on; a fresh collector
    # loaded with that state must yield the batches the uninterrupted run yielded next.
    uninterrupted = _collector(make_chunk_policy(3), total_groups=6)
    try:
        iterator = iter(uninterrupted)
        next(iterator)
        state = uninterrupted.state_dict()
        expected = [batch["trajectories", "episode_reward"].clone() for batch in iterator]
    finally:
        uninterrupted.shutdown()
    assert len(expected) == 2
    resumed = _collector(make_chunk_policy(3), total_groups=6)
    try:
        resumed.load_state_dict(state)
        rest = [batch["trajectories", "episode_reward"].clone() for batch in resumed]
    finally:
        resumed.shutdown()
    assert len(rest) == 2
    for actual, wanted in zip(rest, expected):
        torch.testing.assert_close(actual, wanted)


@pytest.mark.parametrize("kwargs, error, message", [
    ({"num_workers": 0}, ValueError, r"num_workers must be an integer >= 1, got 0\."),
    ({"num_workers": 1.0}, TypeError, r"num_workers must be an integer, got 1.0 \(float\)"),
    ({"num_workers": 2, "groups_per_batch": 3}, ValueError,
     r"groups_per_batch \(3\) must be a positive multiple of num_workers \(2\)"),
    ({"num_workers": 2, "groups_per_batch": 2, "total_groups": 5}, ValueError,
     r"multiple of groups_per_batch=2 \(each batch holds 2 groups\), got 5"),
])
def test_bad_counts_are_refused_by_name_before_any_worker_starts(kwargs, error, message):
    arguments = {"groups_per_batch": 2, "group_size": SLOTS, "max_steps": MAX_STEPS, **kwargs}
    with pytest.raises(error, match=message):
        MultiSyncGroupedCollector(WORKER_ENV, make_chunk_policy(3), **arguments)


def test_the_deprecated_num_groups_still_works_with_a_warning():
    arguments = {"group_size": SLOTS, "max_steps": MAX_STEPS, "num_workers": 2}
    with pytest.warns(DeprecationWarning, match=r"MultiSyncGroupedCollector\(num_groups=...\) is deprecated: "
                                                r"pass groups_per_batch= instead"):
        # Checked under the name it was passed by, before any worker starts.
        with pytest.raises(ValueError, match=r"num_groups \(3\) must be a positive multiple of num_workers \(2\)"):
            MultiSyncGroupedCollector(WORKER_ENV, make_chunk_policy(3), num_groups=3, **arguments)


def test_one_worker_collects_what_an_in_process_grouped_collector_collects():
    policy = make_chunk_policy(3)
    single = GroupedCollector(WORKER_ENV(), make_chunk_policy(3), groups_per_batch=GROUPS_PER_WORKER, group_size=SLOTS,
                              max_steps=MAX_STEPS, total_groups=2, seed=3)
    expected = [batch["trajectories", "episode_reward"].clone() for batch in single]
    single.shutdown()
    multi = MultiSyncGroupedCollector(WORKER_ENV, policy, num_workers=1, groups_per_batch=GROUPS_PER_WORKER,
                                      group_size=SLOTS, max_steps=MAX_STEPS, total_groups=2, seed=3)
    try:
        actual = [batch["trajectories", "episode_reward"].clone() for batch in multi]
    finally:
        multi.shutdown()
    assert len(actual) == 2
    for a, e in zip(actual, expected):
        torch.testing.assert_close(a, e)
