"""GroupedCollector: G groups x K slots of action-chunk rollouts from shared resets."""

from __future__ import annotations

import warnings
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase
from torchrl.envs.batched_envs import BatchedEnvBase
from torchrl.envs.utils import set_exploration_type

from torchrl_tmpo.checks import check_choice, check_integer
from torchrl_tmpo.collectors.group_collector_base import checked_total_groups, renamed_argument
from torchrl_tmpo.data.keys import CollectorKeys, replace_keys
from torchrl_tmpo.data.trajectory_groups import independent_groups
from torchrl_tmpo.envs.shared_reset import pop_error_records, static_attribute
from torchrl_tmpo.modules.action_chunk_policy import GENERATOR_STATE_KEY
from torchrl_tmpo.modules.distribution_actor import DistributionActor
from torchrl_tmpo.torchrl_internals import (
    PARTIAL_STEP_KEY,
    frames_collected,
    send_error_to_runner,
    write_batches_in_place,
)
from torchrl_tmpo.worker_errors import add_note, error_record, rebuild_error

__all__ = ["GroupedCollector", "WORKER_SEED_STRIDE"]

_EPISODE_REWARDS = ("sum", "terminal")
_TRAJECTORY_SCORES = ("length_normalized", "exact")
DONE_NAME = "done"  # the last element of the env's done key that is the union of terminated/truncated
WORKER_SEED_STRIDE = 10_000_019  # a prime: worker w's reset seeds start w strides away
# GroupedCollector.state_dict()'s own entries, beside TorchRL's (the policy's generator: when it has one).
_OWN_STATE_KEYS = ("iteration", "base_seed", "generator")
_OLD_STATE_KEY = "grouped_collector"  # where 0.7's state_dict nested them (still loaded)


class _GroupedCollectorWorkerError(RuntimeError):
    """Deprecated: no longer raised (a worker's error reaches the main process as its own type)."""


def __getattr__(name: str):
    # Deprecated in 0.8 (CHANGELOG): still importable for one release, with a DeprecationWarning.
    if name == "GROUPED_STATE_KEY":
        warnings.warn("GROUPED_STATE_KEY is deprecated: GroupedCollector.state_dict() holds 'iteration', "
                      "'base_seed' and 'generator' at its top level now (a state saved under 'grouped_collector' "
                      "still loads); the name will be removed in the next release.", DeprecationWarning, stacklevel=2)
        return _OLD_STATE_KEY
    if name == "GroupedCollectorWorkerError":
        warnings.warn("GroupedCollectorWorkerError is deprecated and no longer raised: a worker's error reaches the "
                      "main process as the worker's own exception type and message (torchrl_tmpo.worker_errors); the "
                      "name will be removed in the next release.", DeprecationWarning, stacklevel=2)
        return _GroupedCollectorWorkerError
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _group_seed_source(env: EnvBase) -> tuple[str, NestedKey | None] | None:
    """How the env under any transforms shares resets.

    ``("list_of_kwargs", None)`` for a SerialEnv/ParallelEnv, ``("group_seed", key)`` for an env
    with a ``group_seed_key``, None when it cannot. Attributes are read statically: TorchRL's
    ``TransformedEnv`` and batched envs forward unknown attributes (an unstarted ``SerialEnv``
    recurses).
    """
    while env is not None:
        if isinstance(env, BatchedEnvBase):
            return "list_of_kwargs", None
        key = static_attribute(env, "group_seed_key")
        if key is not None:
            return "group_seed", key
        env = static_attribute(env, "base_env")
    return None


_PLAIN_LEAVES = (torch.Tensor, bool, int, float, str, bytes, type(None))
_DROPPED = object()  # marks a non-plain entry that _plain_state leaves out


def _plain_state(value: Any, key: str) -> Any:
    """``value`` as tensors and plain containers (what ``torch.load(weights_only=True)`` reads).

    TensorDicts become dicts; any other object (an env's non-tensor state) is left out with
    a warning naming its key: every batch starts from seeded resets, so none is needed.
    """
    if isinstance(value, TensorDictBase):
        value = value.to_dict()
    if isinstance(value, torch.Size):
        return tuple(value)
    if isinstance(value, dict):
        items = ((name, _plain_state(item, f"{key}[{name!r}]")) for name, item in value.items())
        plain = (OrderedDict if isinstance(value, OrderedDict) else dict)(
            (name, item) for name, item in items if item is not _DROPPED)
        if hasattr(value, "_metadata"):  # nn.Module.state_dict's version info, read by load_state_dict
            plain._metadata = value._metadata
        return plain
    if isinstance(value, (list, tuple)):
        items = [_plain_state(item, f"{key}[{index}]") for index, item in enumerate(value)]
        kept = [item for item in items if item is not _DROPPED]
        return tuple(kept) if isinstance(value, tuple) else kept
    if isinstance(value, _PLAIN_LEAVES):
        return value
    warnings.warn(
        f"GroupedCollector.state_dict leaves out {key} ({type(value).__name__}): only tensors and plain Python "
        "data are saved (torch.load(..., weights_only=True)).",
        stacklevel=3,
    )
    return _DROPPED


def _group_policy(policy: Any) -> Any:
    """The policy as the collector queries it: an ActionChunkPolicy (anything with an
    ``execute_horizon``) as is, a TorchRL stochastic policy wrapped in a DistributionActor."""
    if hasattr(policy, "execute_horizon") or isinstance(policy, DistributionActor):
        return policy
    if callable(getattr(policy, "get_dist", None)):
        return DistributionActor(policy)
    raise TypeError(
        "GroupedCollector needs an ActionChunkPolicy or a single-step TorchRL stochastic policy (a ProbabilisticActor, "
        f"any module with get_dist, or a torchrl_tmpo.modules.DistributionActor), got {type(policy).__name__}."
    )


class GroupedCollector(Collector):
    """Rollouts of G groups x K slots: each group shares one reset, each slot its own action noise.

    The env has batch ``[G * K]`` (slot ``g * K + k``). Every iteration, the K slots of
    group g are reset with the same seed: through ``list_of_kwargs`` on a ``SerialEnv`` /
    ``ParallelEnv`` (possibly inside a ``TransformedEnv``), or through the reset entry named by
    the env's ``group_seed_key`` (natively batched envs such as
    :class:`~torchrl_tmpo.tasks.WallDetourEnv` and the adapters of :mod:`torchrl_tmpo.envs`,
    which may clone a simulator state instead of re-seeding). The policy (an
    :class:`~torchrl_tmpo.modules.ActionChunkPolicy`) is queried, the first ``H'`` actions
    of its chunk are executed one env step at a time (fewer when the episode ends inside the
    chunk or the step budget ``max_steps`` runs out), then it re-observes. A finished slot
    waits (partial steps) until its group is done.

    **Single-step TorchRL policies.** A ``ProbabilisticActor`` (any module with ``get_dist``)
    is taken as is, wrapped in a :class:`~torchrl_tmpo.modules.DistributionActor` (or pass
    one): one action per query (H = H' = 1), each query's transition (the actor's inputs, the
    action, the sampling-time log-density and its reduction code) recorded for the loss to
    rescore; the losses take the same ``DistributionActor``. It samples under the collector's
    ``exploration_type`` (TorchRL's ``Collector`` argument, default ``RANDOM``), as TorchRL's
    collectors do; ``ExplorationType.DETERMINISTIC`` makes the K trajectories of a group
    identical, which the losses warn about.

    Yields one trajectory-group TensorDict (batch ``[G]``, :mod:`torchrl_tmpo.data`) per
    iteration, padded to ``T = ceil(max_steps / H')`` queries so that every batch has the same
    shape: each trajectory's transitions are its T_i queries' sampler transitions, with
    ``path_weight = 1 / T_i`` (the paper's length-normalized chunk score; see
    ``trajectory_score``), plus
    ``("trajectories", "num_queries" | "env_steps" | "ended_inside_chunk")`` ``[G, K]`` and the
    per-query data ``("queries", "valid" | "executed")`` ``[G, K, T]``.

    **Frames are trajectory groups.** A batch's env steps vary (episodes end early, finished
    slots wait), so an env-step budget cannot fit the group structure; and TorchRL counts a
    batch's frames as its ``numel``, which is G here. So the run is bounded by
    ``total_groups``, and this collector refuses ``total_frames`` (naming ``total_groups``)
    and any ``frames_per_batch`` other than ``groups_per_batch``. Under TorchRL's multi-process
    runners, which count frames the same way, one frame is one group: each worker must be
    handed ``frames_per_batch == groups_per_batch`` (``MultiSyncCollector`` and
    ``RayCollector(sync=True)``: ``frames_per_batch = groups_per_batch * num_workers``;
    ``MultiaSyncCollector`` and ``RayCollector(sync=False)``: ``frames_per_batch =
    groups_per_batch``), and their ``total_frames`` counts groups: ``MultiSyncCollector`` with W
    workers yields exactly ``total_frames / (groups_per_batch * W)`` batches.
    ``collector.frames`` / the ``"frames"`` of :meth:`state_dict` count groups too, and
    ``iteration`` the batches collected. These are the counts, ``set_seed`` return and state
    layout of every group collector
    (:class:`~torchrl_tmpo.collectors.group_collector_base.GroupCollectorBase`).

    **Failures.** An env error names its slot when the env is built with
    :func:`~torchrl_tmpo.envs.grouped_env` (:class:`~torchrl_tmpo.envs.shared_reset.SlotEnvFactory`).
    Wherever it was raised, the main process raises the same exception: the slot's own error
    type, message and cause, as a ``SerialEnv`` raises it in-process. From a worker process it
    travels by the one channel of :mod:`torchrl_tmpo.worker_errors` (an error record), with
    notes naming the worker and holding its traceback: from a ``ParallelEnv`` worker built by
    ``grouped_env(..., backend="parallel")`` (TorchRL's own ``worker i dead`` is in a note;
    other ``ParallelEnv`` factories are not instrumented: their error says ``worker i dead``),
    and, for any error of a rollout, from a ``MultiSyncCollector`` / ``MultiaSyncCollector``
    worker (instead of ``At least one process failed``; call the runner's ``shutdown()``
    afterwards as after any error). An env error closes the env and the collector, leaving no
    worker process behind.

    **Checkpoints.** :meth:`state_dict` adds to TorchRL's state (policy weights, frame and
    iteration counters) the entries ``"iteration"`` (the batches collected, which picks the
    next reset seeds and ``traj_ids``), ``"base_seed"`` and, when the ActionChunkPolicy has a
    noise generator, ``"generator"`` (its state), at the top level as in every group
    collector's state (a state saved by 0.7, under ``"grouped_collector"``, still loads). It
    holds tensors and plain Python data only:
    ``torch.load(path, weights_only=True)`` reads it. A fresh collector (fresh env, policy
    with the same architecture) that loads it continues bitwise like the uninterrupted run.
    A policy with ``generator=None`` draws its noise from torch's global RNG, which is not
    saved here: the caller saves ``torch.get_rng_state()`` and restores it with
    ``torch.set_rng_state`` (as the examples' checkpoints do). Env state other than a
    transform's or a batched env's (what TorchRL saves) is not saved: every batch starts from
    seeded resets.

    Args:
        create_env_fn: a ``SerialEnv`` / ``ParallelEnv`` of ``G * K`` envs, or an env with a
            ``group_seed_key`` and batch ``[G * K]`` (either possibly inside a ``TransformedEnv``),
            or a factory of one.
        policy: an ActionChunkPolicy, or a single-step TorchRL stochastic policy (see above).

    Keyword Args:
        groups_per_batch, group_size: G (>= 1), the groups per batch, and K (>= 2).
        max_steps: L (>= 1), the env-step budget of a trajectory.
        episode_reward: ``"sum"`` of step rewards, ``"terminal"`` (last executed step), or a
            callable ``(rewards [N, L], mask [N, L]) -> [N]``, or, when ``record_keys`` are set,
            ``(rewards, mask, steps) -> [N]`` where ``steps`` is the TensorDict ``[N, L]`` of the
            recorded entries (e.g. :class:`~torchrl_tmpo.rewards.SuccessEfficiencyReward`).
            Step ``l`` of a row is that slot's l-th executed step; ``mask`` marks executed steps.
        record_keys: entries of the env's ``"next"`` data to keep per executed step, written to
            ``("steps", key)`` ``[G, K, L]`` (with ``("steps", "valid")``) and their value at
            the last executed step to ``("trajectories", key)`` ``[G, K, ...]`` (e.g.
            ``"success"``, a route label for evaluation, positions for plots).
        trajectory_score: how the layout's ``path_weight`` scores a trajectory from its queries'
            log-densities: ``"length_normalized"`` (default; the paper's score, weight
            ``1 / T_i``: the mean over its T_i queries) or ``"exact"`` (weight 1: the sum, the
            trajectory's exact log-density). The default matters most for step-level policies,
            whose T_i is the episode length: with the exact sum over T = 100 Gaussian steps the
            K scores of a group differ mostly by the sum of their noise magnitudes (a spread
            growing like sqrt(T), unrelated to the reward), so ``p = softmax(s)`` is peaked on
            whichever trajectory drew the smallest noise (``policy_max_prob`` 0.80 on Pendulum,
            and no learning in 50 iterations), while the length-normalized score keeps the
            scores comparable and learned as well as ``FlowGRPOLoss``. ``FlowGRPOLoss`` averages
            its per-transition terms with these weights, so it is unaffected by the scale.
        keys: where the batch entries are written (default
            :class:`~torchrl_tmpo.data.CollectorKeys`; see also :meth:`set_keys`).
        total_groups: groups to collect in all, a multiple of ``groups_per_batch`` (-1: endless);
            each iteration yields G, so ``len(collector) == total_groups // groups_per_batch``.
        seed: base seed of the shared resets: group g of iteration i uses ``seed + i * G + g``,
            plus ``worker_idx * WORKER_SEED_STRIDE`` when a multi-process runner (TorchRL's
            ``MultiSyncCollector`` or ``RayCollector``) passes its ``worker_idx``, so that
            workers never collect the same groups. ``set_seed`` changes it (and returns the next free
            seed, ``seed + WORKER_SEED_STRIDE``). A worker
            ``w > 0`` also reseeds its copy of the policy's noise generator (if it has one)
            with its first reset seed, so that workers never draw the same action noise.
        frames_per_batch: only for TorchRL's runners, which pass it: must equal ``groups_per_batch``.
        total_frames: only ``-1`` (what TorchRL's runners pass); bound the run with ``total_groups``.
        num_groups: deprecated name of ``groups_per_batch``.
        **kwargs: passed to TorchRL's ``Collector``.

    Examples:
        >>> from torchrl.envs import GymEnv, SerialEnv
        >>> from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE
        >>> sampler = FlowSampler(ChunkVelocity(4, 1, observation_dim=3), FlowSDE(0.5), event_shape=(4, 1),
        ...                       num_steps=2)
        >>> policy = ActionChunkPolicy(sampler, execute_horizon=2)
        >>> collector = GroupedCollector(SerialEnv(4, lambda: GymEnv("Pendulum-v1")), policy, groups_per_batch=2,
        ...                              group_size=2, max_steps=5, total_groups=4)
        >>> len(collector)
        2
        >>> td = next(iter(collector))
        >>> td["trajectories", "env_steps"].tolist(), td["trajectories", "num_queries"].tolist()
        ([[5, 5], [5, 5]], [[3, 3], [3, 3]])
        >>> collector.state_dict()["iteration"], collector.iteration, collector.frames
        (1, 1, 2)
        >>> collector.shutdown()
    """

    def __init__(
        self,
        create_env_fn: EnvBase | Callable[..., EnvBase],
        policy,
        *,
        groups_per_batch: int | None = None,
        group_size: int,
        max_steps: int,
        episode_reward: str | Callable = "sum",
        total_groups: int = -1,
        seed: int = 0,
        record_keys: Sequence[NestedKey] = (),
        keys: CollectorKeys | None = None,
        trajectory_score: str = "length_normalized",
        frames_per_batch: int | None = None,
        total_frames: int | None = None,
        num_groups: int | None = None,
        **kwargs,
    ) -> None:
        groups_per_batch, name = renamed_argument("GroupedCollector", "groups_per_batch", groups_per_batch,
                                                  "num_groups", num_groups)
        if groups_per_batch is None:
            raise TypeError("GroupedCollector needs groups_per_batch (G, the trajectory groups per batch).")
        groups_per_batch = check_integer(name, groups_per_batch, minimum=1)
        max_steps = check_integer("max_steps", max_steps, minimum=1)
        group_size = check_integer("group_size", group_size, minimum=2)
        total_groups = checked_total_groups(total_groups, groups_per_batch, endless=True)
        seed = check_integer("seed", seed)
        self.keys = keys if keys is not None else CollectorKeys()
        if total_frames is not None and total_frames != -1:
            raise ValueError(
                f"GroupedCollector counts trajectory groups, not env steps (a batch's env steps vary): pass "
                f"total_groups (a multiple of groups_per_batch={groups_per_batch}) instead of "
                f"total_frames={total_frames!r}."
            )
        if frames_per_batch is not None and frames_per_batch != groups_per_batch:
            raise ValueError(
                f"GroupedCollector's batches hold groups_per_batch={groups_per_batch} trajectory groups, and TorchRL "
                f"counts a batch's frames as its numel: frames_per_batch must be {groups_per_batch} for each "
                f"collector, got {frames_per_batch!r} (MultiSyncCollector: frames_per_batch = groups_per_batch x "
                "num_workers; MultiaSyncCollector: frames_per_batch = groups_per_batch; total_frames then counts "
                "groups). Bound a single collector's run with total_groups."
            )
        if policy is not None:  # refused before TorchRL's Collector tries to wrap it
            _group_policy(policy)
        if not isinstance(create_env_fn, EnvBase):  # a factory, e.g. from MultiSyncCollector's workers
            create_env_fn = create_env_fn(**(kwargs.pop("create_env_kwargs", None) or {}))
        kwargs.pop("use_buffers", None)  # set by MultiCollector; this collector builds its own batches
        if not callable(episode_reward) and episode_reward not in _EPISODE_REWARDS:
            raise ValueError(f"episode_reward must be one of {_EPISODE_REWARDS} or a callable, got {episode_reward!r}.")
        check_choice("trajectory_score", trajectory_score, _TRAJECTORY_SCORES)
        source = _group_seed_source(create_env_fn)
        if source is None:
            raise ValueError(
                f"{type(create_env_fn).__name__} cannot share resets: GroupedCollector needs a SerialEnv or "
                "ParallelEnv (reset with one seed per group through list_of_kwargs) or an env with a "
                "`group_seed_key` (see torchrl_tmpo.envs.shared_reset)."
            )
        self._reset_mode, self._group_seed_key = source
        slots = groups_per_batch * group_size
        if tuple(create_env_fn.batch_size) != (slots,):
            raise ValueError(
                f"the env batch is {tuple(create_env_fn.batch_size)} but G x K = {groups_per_batch} x {group_size} "
                f"needs ({slots},)."
            )
        kwargs.setdefault("auto_register_policy_transforms", False)  # the chunk policy needs no env transform
        # TorchRL's own frame settings are placeholders (this class overrides rollout); the
        # group counts are set below.
        super().__init__(create_env_fn, policy, frames_per_batch=slots, total_frames=-1, use_buffers=False,
                         **kwargs)
        self.total_groups = total_groups
        self.total_frames = total_groups if total_groups > 0 else float("inf")  # counted in groups
        self.requested_frames_per_batch = groups_per_batch  # len(collector), TorchRL's progress stats
        self.groups_per_batch, self.group_size, self.max_steps = groups_per_batch, group_size, max_steps
        self.episode_reward = episode_reward
        self._base_seed = seed
        self.seed = self._base_seed + (self.worker_idx or 0) * WORKER_SEED_STRIDE
        self.record_keys = list(record_keys)
        self.trajectory_score = trajectory_score
        # MultiCollector workers may get the policy through policy_factory: use the built one.
        self.chunk_policy = _group_policy(policy if policy is not None else self.policy)
        if self.worker_idx and getattr(self.chunk_policy, "generator", None) is not None:
            # Every worker of a multi-process runner holds a pickled copy of the policy, noise
            # generator state included: worker w > 0 reseeds its copy from its own reset seed, so
            # no two workers replay the same action noise (worker 0 keeps the policy's stream).
            self.chunk_policy.generator.manual_seed(self.seed)
        # A DistributionActor acts one step per query (H = H' = 1).
        self._single_step = isinstance(self.chunk_policy, DistributionActor)
        self.execute_horizon = 1 if self._single_step else self.chunk_policy.execute_horizon
        self.max_queries = -(-max_steps // self.execute_horizon)
        if self.return_same_td:
            # Multi-process runners share the first batch's memory and then only signal: every
            # batch is written in place into it (fixed shapes, see max_queries).
            write_batches_in_place(self)
        self.iteration = 0  # batches collected (picks the reset seeds and traj_ids)
        self._shared_batch = None  # under multi-process runners: the batch every rollout writes into
        # The env's "done" (it also lists "terminated" / "truncated"; "done" is their union).
        dones = [key for key in self.env.done_keys if (key if isinstance(key, str) else key[-1]) == DONE_NAME]
        self._done_key = dones[0] if dones else self.env.done_keys[0]

    def set_keys(self, **renamed: NestedKey) -> GroupedCollector:
        """Renames where batches are written (fields of :class:`~torchrl_tmpo.data.CollectorKeys`).

        The loss reads the same entries after ``loss.set_keys(...)`` with the same new names.
        ``traj_ids`` is read by TorchRL's multi-process runners: keep its default there.
        """
        self.keys = replace_keys(self.keys, **renamed)
        return self

    @property
    def num_groups(self) -> int:
        """Deprecated name of ``groups_per_batch``."""
        warnings.warn("GroupedCollector.num_groups is deprecated: use groups_per_batch; the old name will be removed "
                      "in the next release.", DeprecationWarning, stacklevel=2)
        return self.groups_per_batch

    @property
    def frames(self) -> int:
        """Trajectory groups yielded so far (TorchRL's frame counter; see the class docstring)."""
        return frames_collected(self)

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        """Sets the base seed of the shared resets (and the env's).

        Returns:
            ``seed + WORKER_SEED_STRIDE``, the next free seed (TorchRL's convention).

        Raises:
            TypeError: if ``seed`` is not an integer.
        """
        seed = check_integer("seed", seed)
        self._base_seed = seed
        self.seed = self._base_seed + (self.worker_idx or 0) * WORKER_SEED_STRIDE
        super().set_seed(seed, static_seed=static_seed)
        return seed + WORKER_SEED_STRIDE

    def state_dict(self) -> dict:
        """TorchRL's collector state plus the collector's own ``"iteration"``, ``"base_seed"``, ``"generator"``.

        The same top-level entries as every group collector's state: ``"iteration"`` (int, the
        batches collected), ``"base_seed"`` (int) and, when the ActionChunkPolicy has a noise
        generator, ``"generator"`` (its state, a uint8 tensor); beside them TorchRL's entries
        (``"policy_state_dict"``, ``"env_state_dict"``, ``"frames"``, ``"iter"``, ...). Tensors
        and plain Python data only (``torch.load(..., weights_only=True)``). Torch's global RNG,
        the noise source of a policy without a generator, is not included.
        """
        state = _plain_state(super().state_dict(), "state_dict()")
        clash = [key for key in _OWN_STATE_KEYS if key in state]
        if clash:  # a TorchRL release that writes one of these names would be overwritten silently
            raise RuntimeError(f"TorchRL's collector state now has {clash}: GroupedCollector's own entries clash.")
        state["iteration"], state["base_seed"] = int(self.iteration), int(self._base_seed)
        generator_state = self._generator_state_dict()
        if generator_state:
            state["generator"] = next(iter(generator_state.values()))
        return state

    def load_state_dict(self, state_dict: dict, **kwargs) -> None:
        """Loads :meth:`state_dict` (TorchRL's part first); the next batch continues the saved run.

        A state saved by torchrl_tmpo 0.7 (the own entries nested under ``"grouped_collector"``,
        the generator as ``"policy_generator_state"``) loads too, with a ``DeprecationWarning``.

        Raises:
            KeyError: if the state has no ``"iteration"`` or ``"base_seed"`` (nor a 0.7 entry).
            ValueError: if the state's noise generator and the policy's do not match (one has
                none).
        """
        own = {key: state_dict[key] for key in _OWN_STATE_KEYS if key in state_dict}
        if "iteration" not in own and _OLD_STATE_KEY in state_dict:
            warnings.warn(f"this GroupedCollector state has the 0.7 layout (its entries under {_OLD_STATE_KEY!r}): "
                          "it loads, but save it again to get the current layout ('iteration', 'base_seed', "
                          "'generator' at the top level); the old layout will not load after the next release.",
                          DeprecationWarning, stacklevel=2)
            old = state_dict[_OLD_STATE_KEY]
            own = {"iteration": old["iteration"], "base_seed": old["base_seed"]}
            if old.get("policy_generator_state") is not None:
                own["generator"] = old["policy_generator_state"]
        missing = [key for key in ("iteration", "base_seed") if key not in own]
        if missing:
            raise KeyError(
                f"the state has no {missing} entry (the batch count and base seed of a GroupedCollector's "
                f"state_dict); it has {sorted(map(str, state_dict))}."
            )
        torchrl_state = {key: value for key, value in state_dict.items()
                         if key not in _OWN_STATE_KEYS and key != _OLD_STATE_KEY}
        super().load_state_dict(torchrl_state, **kwargs)
        # Multi-process runners ship worker states as TensorDicts: numbers come back as tensors.
        self.iteration = int(own["iteration"])
        self._base_seed = int(own["base_seed"])
        self.seed = self._base_seed + (self.worker_idx or 0) * WORKER_SEED_STRIDE
        generator_state = own.get("generator")
        load_generator = getattr(self.chunk_policy, "load_generator_state_dict", None)
        if load_generator is not None:
            load_generator({} if generator_state is None else {GENERATOR_STATE_KEY: generator_state})
        elif generator_state is not None:
            raise ValueError(
                f"the state holds 'generator' (a policy's noise generator) but the policy "
                f"{type(self.chunk_policy).__name__} has no load_generator_state_dict."
            )

    def _generator_state_dict(self) -> dict:
        state = getattr(self.chunk_policy, "generator_state_dict", None)
        return state() if state is not None else {}

    def _shared_reset(self) -> TensorDictBase:
        seeds = [self.seed + self.iteration * self.groups_per_batch + g for g in range(self.groups_per_batch)]
        slot_seeds = [seed for seed in seeds for _ in range(self.group_size)]
        if self._reset_mode == "group_seed":
            request = TensorDict({self._group_seed_key: torch.tensor(slot_seeds)}, batch_size=self.env.batch_size)
            return self._env_call(self.env.reset, request)
        return self._env_call(self.env.reset, list_of_kwargs=[{"seed": seed} for seed in slot_seeds])

    def _episode_reward(self, rewards: torch.Tensor, mask: torch.Tensor, steps: TensorDictBase) -> torch.Tensor:
        if callable(self.episode_reward):
            if self.record_keys:
                return self.episode_reward(rewards, mask, steps)
            return self.episode_reward(rewards, mask)
        if self.episode_reward == "sum":
            return (rewards * mask).sum(-1)
        last = (mask.long().cumsum(-1) == mask.sum(-1, keepdim=True)) & mask
        return (rewards * last).sum(-1)

    @torch.no_grad()
    def rollout(self) -> TensorDictBase:
        """One batch of G groups (see the class docstring); errors are reported as described there."""
        try:
            # As TorchRL's collectors: a TorchRL policy samples under the collector's exploration type.
            with set_exploration_type(self.exploration_type):
                return self._collect_groups()
        except Exception as error:
            # Inside a TorchRL worker process the parent only sees the worker die: send it the
            # error's record, which it raises as this very error (torchrl_tmpo.worker_errors).
            if self.worker_idx is not None:
                send_error_to_runner(error_record(
                    error, f"GroupedCollector worker {self.worker_idx} of a TorchRL multi-process collector, during a "
                           "rollout"))
            raise

    def _env_call(self, method: Callable[..., TensorDictBase], *args, **kwargs) -> TensorDictBase:
        """``method(*args, **kwargs)``; on an env error, close everything and raise the slot's own error."""
        try:
            return method(*args, **kwargs)
        except Exception as error:
            # A ParallelEnv worker's own error never left it (TorchRL raises "worker i dead");
            # SlotEnvFactory sent its record, raised here as that error (torchrl_tmpo.worker_errors).
            records = pop_error_records(self.env)
            # Leave no worker process behind (a ParallelEnv's other workers are alive); closing
            # complains about the failed worker: the env's error is the one to report.
            try:
                self.env.close(raise_if_closed=False)
            except Exception:
                pass
            self.shutdown(raise_on_error=False)
            if not records:  # raised in this process (a SerialEnv, a natively batched env): as is
                raise
            worker_error = rebuild_error(records[0])
            for other in records[1:]:
                add_note(worker_error, f"{other.get('origin')} failed too: {other.get('type')}: {other.get('message')}")
            add_note(worker_error, f"TorchRL reported: {type(error).__name__}: {error}")
            raise worker_error  # noqa: B904 - its cause is the worker's own (rebuilt) cause

    def _collect_groups(self) -> TensorDictBase:
        policy = self.chunk_policy
        slots, horizon = self.groups_per_batch * self.group_size, self.execute_horizon
        td = self._shared_reset()
        active = torch.ones(slots, dtype=torch.bool)
        env_steps = torch.zeros(slots, dtype=torch.long)
        ended_inside = torch.zeros(slots, dtype=torch.bool)
        queries, executed, rewards, reward_mask, records = [], [], [], [], []
        while active.any():
            td = policy(td)
            queries.append((td.get(policy.transitions_key).clone(), active.clone()))
            chunk = td.get(policy.action_key)
            if self._single_step:  # one action [N, A]: a chunk of one
                chunk = chunk.unsqueeze(1)
            if chunk.shape[1] < horizon:
                raise ValueError(
                    f"the policy wrote a chunk of {chunk.shape[1]} actions at {policy.action_key!r} (shape "
                    f"{tuple(chunk.shape)}) but execute_horizon H'={horizon}: the chunk must hold >= H' actions."
                )
            prefix = torch.where(active, (self.max_steps - env_steps).clamp(max=horizon), 0)
            taken = torch.zeros(slots, dtype=torch.long)
            for j in range(horizon):
                step_mask = active & (j < prefix)
                if not step_mask.any():
                    break
                td.set(self.env.action_key, chunk[:, j])
                td.set(PARTIAL_STEP_KEY, step_mask)
                out = self._env_call(self.env.step, td)
                next_td = out.get("next")
                done = next_td.get(self._done_key).reshape(slots)
                rewards.append(next_td.get(self.env.reward_key).reshape(slots))
                reward_mask.append(step_mask)
                if self.record_keys:
                    if not records:  # the env's outputs do not change during a rollout: check once
                        self._check_record_keys(next_td)
                    records.append(next_td.select(*self.record_keys).reshape(slots).clone())
                taken += step_mask
                env_steps += step_mask
                ended = step_mask & done
                ended_inside |= ended & (j < prefix - 1)
                active &= ~ended
                # The next root is the step's "next" (fresh every step, so safe to write into): it
                # holds the observations the policy reads; ~15% cheaper per step than step_mdp.
                td = next_td
            executed.append(taken)
            active &= env_steps < self.max_steps
        # Pad to the most queries a budget allows, so every batch has the same shape.
        for _ in range(len(queries), self.max_queries):
            # A copy of a real query (valid times for the kernels), masked out by weight 0.
            queries.append((queries[0][0].clone(), torch.zeros(slots, dtype=torch.bool)))
            executed.append(torch.zeros(slots, dtype=torch.long))
        self.iteration += 1
        steps = self._compact_steps(torch.stack(reward_mask, -1), torch.stack(rewards, -1), records)
        out = self._layout(queries, executed, steps, env_steps, ended_inside)
        if not self.return_same_td:
            return out
        # Multi-process runners read every batch from the first one's (shared) memory.
        if self._shared_batch is None:
            self._shared_batch = out
        else:
            self._shared_batch.update_(out)
        return self._shared_batch

    def _check_record_keys(self, next_td: TensorDictBase) -> None:
        missing = [key for key in self.record_keys if key not in next_td.keys(True)]
        if missing:
            raise KeyError(
                f"record_keys {missing} are not in the env's step output; it has {sorted(map(str, next_td.keys(True, True)))}."
            )

    def _compact_steps(self, mask: torch.Tensor, rewards: torch.Tensor, records: list) -> TensorDict:
        """Per-slot executed steps [N, L]: env calls where a slot waited are squeezed out."""
        slots = mask.shape[0]
        position = torch.where(mask, mask.long().cumsum(-1) - 1, self.max_steps)  # waits go to a dropped column
        steps = TensorDict({self.keys.step_reward: rewards}, batch_size=mask.shape)
        if records:
            steps.update(torch.stack(records, 1))
        compact = steps.new_zeros(slots, self.max_steps + 1)
        rows = torch.arange(slots).unsqueeze(-1).expand_as(position)
        compact[rows.reshape(-1), position.reshape(-1)] = steps.reshape(-1)
        compact = compact[:, : self.max_steps]
        compact.set(self.keys.steps_valid, torch.arange(self.max_steps) < mask.sum(-1, keepdim=True))
        return compact

    def _layout(self, queries, executed, steps, env_steps, ended_inside) -> TensorDict:
        groups, size = self.groups_per_batch, self.group_size
        valid = torch.stack([mask for _, mask in queries], -1)  # [N, T]
        transitions = torch.stack([record for record, _ in queries], 1)  # [N, T, n]
        num_queries = valid.sum(-1)
        steps_per_query = transitions.batch_size[-1]
        weight = valid.float()
        if self.trajectory_score == "length_normalized":
            weight = weight / num_queries.clamp_min(1).unsqueeze(-1)
        weight = weight.unsqueeze(-1).expand(*valid.shape, steps_per_query)
        # Own memory: with T = 1 query the reshape below stays an expanded view, which the
        # multi-process runners' in-place batch writes (update_) refuse to write into.
        weight = weight.contiguous()
        keys = self.keys
        valid_steps = steps.get(keys.steps_valid)
        episode_reward = self._episode_reward(steps.get(keys.step_reward), valid_steps, steps.select(*self.record_keys))
        episode_reward = episode_reward.reshape(groups, size)
        td = independent_groups(
            transitions.reshape(groups, size, -1), episode_reward, weight.reshape(groups, size, -1), keys=keys
        )
        td.set(keys.num_queries, num_queries.reshape(groups, size))
        td.set(keys.env_steps, env_steps.reshape(groups, size))
        td.set(keys.ended_inside_chunk, ended_inside.reshape(groups, size))
        td.set(keys.queries_valid, valid.reshape(groups, size, -1))
        td.set(keys.queries_executed, torch.stack(executed, -1).reshape(groups, size, -1))
        if self.record_keys:
            last = (env_steps - 1).clamp_min(0)
            recorded = steps.select(*self.record_keys, keys.steps_valid)
            td.set(keys.steps, recorded.reshape(groups, size, -1))
            final = recorded.exclude(keys.steps_valid)[torch.arange(len(last)), last]
            for key, value in final.items(True, True):
                td.set(("trajectories",) + ((key,) if isinstance(key, str) else key), value.reshape(groups, size, *value.shape[1:]))
        # One trajectory id per group, the bookkeeping TorchRL's multi-process collectors read.
        first = (self.iteration - 1) * groups
        td.set(keys.traj_ids, torch.arange(first, first + groups))
        return td
