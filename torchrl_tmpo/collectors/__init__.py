"""Collectors that emit trajectory groups: the T2I tree collector (with its branch schedulers),
independent groups of K samples per context, and the grouped action-chunk collector (with its
episode rewards in :mod:`torchrl_tmpo.rewards`). Policies only sample and score; groups are built here."""

from torchrl_tmpo._deprecation import moved_names
from torchrl_tmpo.collectors.group_collector_base import GroupCollectorBase
from torchrl_tmpo.collectors.grouped_collector import GroupedCollector
from torchrl_tmpo.collectors.independent_group_collector import IndependentGroupCollector
from torchrl_tmpo.collectors.multi_sync_grouped_collector import MultiSyncGroupedCollector
from torchrl_tmpo.collectors.schedulers import (
    BranchScheduler,
    CoarseToFineScheduler,
    FixedScheduler,
    RandomWindowScheduler,
    SlidingWindowScheduler,
    truncated_geometric_pmf,
)
from torchrl_tmpo.collectors.tree_collector import TreeCollector, tree_nfe
from torchrl_tmpo.data.trajectory_groups import independent_groups

__all__ = [
    "BranchScheduler",
    "CoarseToFineScheduler",
    "FixedScheduler",
    "GroupCollectorBase",
    "GroupedCollector",
    "IndependentGroupCollector",
    "MultiSyncGroupedCollector",
    "RandomWindowScheduler",
    "SlidingWindowScheduler",
    "TreeCollector",
    "independent_groups",
    "tree_nfe",
    "truncated_geometric_pmf",
]

# Moved in 0.8 (CHANGELOG "Changed"): a pure reward, now in torchrl_tmpo.rewards. Still importable from
# here for one release, with a DeprecationWarning.
__getattr__ = moved_names(__name__, {"SuccessEfficiencyReward": "torchrl_tmpo.rewards"})
