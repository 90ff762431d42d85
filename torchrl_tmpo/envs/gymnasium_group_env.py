"""GymnasiumGroupEnv: N gymnasium envs stepped in one process as ONE TorchRL env of batch [N].

A ``SerialEnv`` of N ``GymEnv`` pays TorchRL's per-env step overhead (spec checks, TensorDict
building, done handling) N times per batch step; this env pays it once per batch step and
calls the N gymnasium envs in a plain Python loop, so it approaches a raw gymnasium loop on
simulator-bound envs. It shares resets within groups of slots through its ``group_seed_key``
(the protocol of :class:`~torchrl_tmpo.collectors.GroupedCollector`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_tmpo.torchrl_internals import PARTIAL_RESET_KEY, PARTIAL_STEP_KEY

__all__ = ["GymnasiumGroupEnv", "SHARE_STRATEGIES"]

# Entries this env reads and writes (TorchRL's conventions, plus the shared-reset request).
GROUP_SEED_KEY = "group_seed"
ACTION_KEY = "action"
OBSERVATION_KEY = "observation"  # the entry of a Box observation space (GymEnv's name)
REWARD_KEY = "reward"
DONE_KEY, TERMINATED_KEY, TRUNCATED_KEY = "done", "terminated", "truncated"
SUCCESS_KEY = "success"
# TorchRL's partial-step and partial-reset masks (EnvBase.step / reset pass them on to _step / _reset).
STEP_MASK_KEY, RESET_MASK_KEY = PARTIAL_STEP_KEY, PARTIAL_RESET_KEY
# info entries that carry a per-step success flag: gymnasium-robotics Fetch / metaworld & PointMaze.
SUCCESS_INFO_KEYS = ("is_success", "success")
SHARE_SEED, SHARE_CLONE = "seed", "clone"  # the shared-reset strategies (see GymnasiumGroupEnv)
SHARE_STRATEGIES = (SHARE_SEED, SHARE_CLONE)


def _box_spec(space: gymnasium.spaces.Box, batch: int, name: str) -> Bounded | Unbounded:
    """A TorchRL spec of batch ``[batch]`` in the space's own dtype (no cast: values stay exact)."""
    if not isinstance(space, gymnasium.spaces.Box):
        raise TypeError(
            f"GymnasiumGroupEnv supports Box spaces (and Dict of Box observations); {name} is "
            f"{type(space).__name__}: {space}."
        )
    dtype = torch.from_numpy(np.zeros((), dtype=space.dtype)).dtype
    shape = (batch, *space.shape)
    low, high = np.asarray(space.low), np.asarray(space.high)
    if np.isfinite(low).all() and np.isfinite(high).all():
        return Bounded(low=torch.as_tensor(low).expand(shape), high=torch.as_tensor(high).expand(shape),
                       shape=shape, dtype=dtype)
    # Partly infinite bounds (e.g. metaworld's object entries): TorchRL has no mixed spec.
    return Unbounded(shape=shape, dtype=dtype)


class GymnasiumGroupEnv(EnvBase):
    """N gymnasium envs in one process as one batch-locked TorchRL env of batch ``[N]``.

    Entries (batch ``[N]``):

    * observations: a ``Box`` space gives ``"observation"``; a ``Dict`` of ``Box`` gives one entry
      per key (Fetch / PointMaze: ``"observation"``, ``"achieved_goal"``, ``"desired_goal"``).
      Values keep the space's dtype (float64 for MuJoCo envs): they are bitwise the gymnasium
      values (an :class:`~torchrl_tmpo.modules.ActionChunkPolicy` casts them to its dtype; an
      env that returns another dtype than its space declares is cast to the space's).
    * ``"action"`` ``[N, *A]`` (a ``Box`` space, its dtype); ``"reward"`` ``[N, 1]`` float64
      (gymnasium's Python float, exact); ``"done"`` / ``"terminated"`` / ``"truncated"`` ``[N, 1]``;
    * ``"success"`` ``[N, 1]`` bool: the step's ``info["is_success"]`` or ``info["success"]``
      (gymnasium-robotics, metaworld), False for envs that report neither, and False after a reset.

    **Shared resets.** ``env.reset(TensorDict({"group_seed": seeds}, [N]))`` (int64 ``[N]``, the
    :class:`~torchrl_tmpo.collectors.GroupedCollector` protocol, see :attr:`group_seed_key`)
    gives slots with equal seeds bitwise-identical initial states:

    * ``share="seed"``: every slot runs ``reset(seed=s)`` (gymnasium envs are deterministic
      given the reset seed);
    * ``share="clone"``: for each distinct seed, the first slot holding it runs
      ``reset(seed=s)``; ``get_state(env)`` is read from it once and ``set_state(env, state)``
      written into every other slot with that seed, whose observation is then rebuilt by
      ``get_observation(env)``. For envs whose reset ignores the seed or is costly: one reset
      per group instead of K. ``set_state`` must restore everything that defines the episode
      (wrapper counters such as ``TimeLimit``'s included) and must not alias ``state``.

    A reset without the seed entry resets every slot with ``seed=None`` (each env continues
    its own random stream), or, after :meth:`set_seed` ``(s)``, slot i with ``s + i`` once.
    A ``"_reset"`` mask ``[N, 1]`` resets only its slots; the others keep their state and
    report their current entries.

    **Partial steps.** A boolean ``"_step"`` ``[N]`` steps only its True slots; the others are
    not stepped and report their current observation, reward 0, and their current done and
    success flags. An error raised by a slot's env is re-raised as a ``RuntimeError`` naming
    the slot (``"the env of slot 3 raised during a step: ..."``), chained to the original.
    After :meth:`close` (TorchRL closes the env when a collector finishes) a reset or step
    raises a ``RuntimeError`` saying the env is closed.

    Args:
        make_env: builds one gymnasium env (picklable to be used in TorchRL's multi-process
            collectors, e.g. ``functools.partial(gymnasium.make, "FetchReach-v4")``); or a sequence
            of ``num_envs`` such builders, one per slot (e.g. several tasks in one batch, each
            group of slots one task), whose observation and action spaces must agree.
            collectors, e.g. ``functools.partial(gymnasium.make, "FetchReach-v4")``).
        num_envs: N, the batch size (G x K for the GroupedCollector).

    Keyword Args:
        share: ``"seed"`` or ``"clone"`` (see above).
        get_state, set_state, get_observation: the callables of ``share="clone"``.
        device: where the TensorDicts live (the envs run on the CPU).

    Examples:
        >>> import functools
        >>> env = GymnasiumGroupEnv(functools.partial(gymnasium.make, "Pendulum-v1"), num_envs=4)
        >>> td = env.reset(TensorDict({env.group_seed_key: torch.tensor([0, 0, 1, 1])}, [4]))
        >>> obs = td["observation"]
        >>> bool((obs[0] == obs[1]).all()), bool((obs[1] == obs[2]).all())
        (True, False)
        >>> td["action"] = torch.ones(4, 1)
        >>> td["_step"] = torch.tensor([True, True, True, False])  # slot 3 waits
        >>> out = env.step(td)["next"]
        >>> out["reward"].shape, out["reward"][3].item(), bool((out["observation"][3] == obs[3]).all())
        (torch.Size([4, 1]), 0.0, True)
        >>> env.close()
    """

    #: The reset entry that carries one seed per slot (read by the GroupedCollector).
    group_seed_key: str = GROUP_SEED_KEY

    def __init__(
        self,
        make_env: Callable[[], gymnasium.Env] | Sequence[Callable[[], gymnasium.Env]],
        num_envs: int,
        *,
        share: str = SHARE_SEED,
        get_state: Callable[[gymnasium.Env], Any] | None = None,
        set_state: Callable[[gymnasium.Env, Any], None] | None = None,
        get_observation: Callable[[gymnasium.Env], Any] | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
        if share not in SHARE_STRATEGIES:
            raise ValueError(f"share must be one of {SHARE_STRATEGIES}, got {share!r}.")
        missing = [name for name, fn in (("get_state", get_state), ("set_state", set_state),
                                         ("get_observation", get_observation)) if fn is None]
        if share == SHARE_CLONE and missing:
            raise ValueError(f"share='clone' needs get_state, set_state and get_observation; missing {missing}.")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.make_env, self.share = make_env, share
        # Not get_state / set_state: EnvBase has a set_state method of its own.
        self._clone_get_state, self._clone_set_state = get_state, set_state
        self._clone_get_observation = get_observation
        self.envs: list[gymnasium.Env] = self._build_envs(make_env, num_envs)
        self._pending_seed: int | None = None
        self._all_slots = list(range(num_envs))
        self._make_specs(self.envs[0])
        # Current entries of every slot, written row by row (a masked-out slot keeps its row).
        self._observations = {key: np.zeros(spec.shape, dtype=self._numpy_dtypes[key])
                              for key, spec in self.observation_spec.items() if key != SUCCESS_KEY}
        self._reward = np.zeros((num_envs, 1), dtype=np.float64)
        self._terminated = np.zeros((num_envs, 1), dtype=bool)
        self._truncated = np.zeros((num_envs, 1), dtype=bool)
        self._success = np.zeros((num_envs, 1), dtype=bool)
        self._group_seeds = np.full(num_envs, -1, dtype=np.int64)

    # ----------------------------------------------------------------------------- specs
    @staticmethod
    def _build_envs(make_env, num_envs: int) -> list[gymnasium.Env]:
        """One env per slot, from one builder or from one builder per slot (their spaces checked)."""
        if callable(make_env):
            return [make_env() for _ in range(num_envs)]
        builders = list(make_env)
        if len(builders) != num_envs or not all(callable(builder) for builder in builders):
            raise ValueError(f"make_env must be one callable or a sequence of num_envs ({num_envs}) callables, "
                             f"got {len(builders)} item(s).")
        envs = [builder() for builder in builders]
        first = envs[0]
        for slot, env in enumerate(envs[1:], start=1):
            for name in ("observation_space", "action_space"):
                if _space_shapes(getattr(env, name)) != _space_shapes(getattr(first, name)):  # bounds may differ
                    for other in envs:
                        other.close()
                    raise ValueError(f"the env of slot {slot} has {name} {getattr(env, name)}, but slot 0's is "
                                     f"{getattr(first, name)}: every slot must have the same spaces.")
        return envs

    def _make_specs(self, env: gymnasium.Env) -> None:
        num_envs = self.batch_size[0]
        space = env.observation_space
        if isinstance(space, gymnasium.spaces.Dict):
            spaces = dict(space.spaces)
        else:
            spaces = {OBSERVATION_KEY: space}
        if SUCCESS_KEY in spaces:
            raise ValueError(f"the observation space has a {SUCCESS_KEY!r} entry, which this env writes itself.")
        observations = {key: _box_spec(sub, num_envs, f"observation space {key!r}") for key, sub in spaces.items()}
        self._numpy_dtypes = {key: sub.dtype for key, sub in spaces.items()}
        self._observation_keys = tuple(spaces)
        self._dict_observations = isinstance(space, gymnasium.spaces.Dict)
        self.observation_spec = Composite(
            **observations, **{SUCCESS_KEY: Binary(n=1, shape=(num_envs, 1), dtype=torch.bool)},
            shape=(num_envs,),
        )
        self._action_space = env.action_space
        self.action_spec = _box_spec(env.action_space, num_envs, "the action space")
        self._action_shape = tuple(env.action_space.shape)
        self.reward_spec = Unbounded(shape=(num_envs, 1), dtype=torch.float64)
        flag = Binary(n=1, shape=(num_envs, 1), dtype=torch.bool)
        self.done_spec = Composite(**{DONE_KEY: flag.clone(), TERMINATED_KEY: flag.clone(),
                                      TRUNCATED_KEY: flag.clone()}, shape=(num_envs,))
        # The seed entry is state: TorchRL transforms then pass it through to _reset.
        self.state_spec = Composite(
            **{self.group_seed_key: Unbounded(shape=(num_envs,), dtype=torch.int64)}, shape=(num_envs,)
        )

    # ----------------------------------------------------------------------------- helpers
    def _write_observation(self, slot: int, observation: Any) -> None:
        if self._dict_observations:
            for key in self._observation_keys:
                self._observations[key][slot] = observation[key]
        else:
            self._observations[OBSERVATION_KEY][slot] = observation

    def _output(self) -> TensorDict:
        """The current entries of every slot (copied: the buffers are rewritten next step)."""
        entries = {key: torch.from_numpy(buffer.copy()) for key, buffer in self._observations.items()}
        entries[SUCCESS_KEY] = torch.from_numpy(self._success.copy())
        entries[REWARD_KEY] = torch.from_numpy(self._reward.copy())
        entries[TERMINATED_KEY] = torch.from_numpy(self._terminated.copy())
        entries[TRUNCATED_KEY] = torch.from_numpy(self._truncated.copy())
        entries[DONE_KEY] = entries[TERMINATED_KEY] | entries[TRUNCATED_KEY]
        out = TensorDict(entries, batch_size=self.batch_size)
        return out if self.device == torch.device("cpu") else out.to(self.device)

    def _slot_mask(self, tensordict: TensorDictBase | None, key: str) -> list[int]:
        """The slots a ``key`` mask selects (all slots without one)."""
        num_envs = self.batch_size[0]
        mask = tensordict.get(key, None) if tensordict is not None else None
        if mask is None:
            return self._all_slots
        if mask.numel() != num_envs or mask.dtype != torch.bool:
            raise ValueError(
                f"{key!r} must be a bool mask of {num_envs} slots, got {mask.dtype} of shape {tuple(mask.shape)}."
            )
        return np.flatnonzero(mask.cpu().numpy()).tolist()  # numpy: a few us cheaper than torch here

    def _reset_seeds(self, tensordict: TensorDictBase | None) -> list[int | None]:
        num_envs = self.batch_size[0]
        seeds = tensordict.get(self.group_seed_key, None) if tensordict is not None else None
        if seeds is None:
            if self._pending_seed is None:
                return [None] * num_envs
            first, self._pending_seed = self._pending_seed, None
            return [first + slot for slot in range(num_envs)]
        if seeds.is_floating_point() or seeds.dtype == torch.bool or seeds.numel() != num_envs:
            raise ValueError(
                f"{self.group_seed_key!r} must hold one integer seed per slot ({num_envs}), got "
                f"{seeds.dtype} of shape {tuple(seeds.shape)}."
            )
        return [int(seed) for seed in seeds.reshape(-1).tolist()]

    def _reset_slot(self, slot: int, seed: int | None) -> None:
        try:
            observation, _ = self.envs[slot].reset(seed=seed)
        except Exception as error:
            raise RuntimeError(f"the env of slot {slot} raised during a reset: {error!r}") from error
        self._write_observation(slot, observation)

    def _check_open(self, action: str) -> None:
        # close() drops the gymnasium envs (TorchRL closes an env when a collector finishes).
        if not self.envs:
            raise RuntimeError(
                f"cannot {action} {type(self).__name__}(num_envs={self.batch_size[0]}): it is closed (its gymnasium "
                "envs were closed, e.g. by a collector that reached its total or was shut down); build a new one."
            )

    # ----------------------------------------------------------------------------- EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._check_open("reset")
        slots = self._slot_mask(tensordict, RESET_MASK_KEY)
        seeds = self._reset_seeds(tensordict)
        for slot in slots:  # reported back as the state entry (-1: reset without a seed)
            self._group_seeds[slot] = -1 if seeds[slot] is None else seeds[slot]
        sources: dict[int, Any] = {}  # seed -> state of the slot that reset with it (clone)
        for slot in slots:
            seed = seeds[slot]
            if self.share == SHARE_SEED or seed is None:
                self._reset_slot(slot, seed)
            elif seed not in sources:
                self._reset_slot(slot, seed)
                try:
                    sources[seed] = self._clone_get_state(self.envs[slot])
                except Exception as error:
                    raise RuntimeError(f"the env of slot {slot} raised while reading its state: {error!r}") from error
            else:
                env = self.envs[slot]
                try:
                    self._clone_set_state(env, sources[seed])
                    observation = self._clone_get_observation(env)
                except Exception as error:
                    raise RuntimeError(f"the env of slot {slot} raised while cloning a state: {error!r}") from error
                self._write_observation(slot, observation)
        for flags in (self._reward, self._terminated, self._truncated, self._success):
            flags[slots] = 0
        out = self._output().exclude(REWARD_KEY)
        return out.set(self.group_seed_key, torch.from_numpy(self._group_seeds.copy()).to(out.device))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._check_open("step")
        action = tensordict.get(ACTION_KEY, None)
        expected = (self.batch_size[0], *self._action_shape)
        if action is None or tuple(action.shape) != expected:
            got = "no entry" if action is None else f"shape {tuple(action.shape)}"
            raise ValueError(f"{type(self).__name__} expects {ACTION_KEY!r} of shape {expected}, got {got}.")
        # One conversion for the batch; rows are then views (the gymnasium envs get ndarrays).
        actions = action.detach().cpu().numpy()
        if actions.dtype != self._action_space.dtype:
            actions = actions.astype(self._action_space.dtype)
        self._reward.fill(0.0)
        for slot in self._slot_mask(tensordict, STEP_MASK_KEY):
            try:
                observation, reward, terminated, truncated, info = self.envs[slot].step(actions[slot])
            except Exception as error:
                raise RuntimeError(f"the env of slot {slot} raised during a step: {error!r}") from error
            self._write_observation(slot, observation)
            self._reward[slot, 0] = reward
            self._terminated[slot, 0] = terminated
            self._truncated[slot, 0] = truncated
            self._success[slot, 0] = self._info_success(info)
        return self._output()

    @staticmethod
    def _info_success(info: dict) -> bool:
        for key in SUCCESS_INFO_KEYS:
            if key in info:
                return bool(info[key])
        return False

    def _set_seed(self, seed: int | None) -> None:
        # Like SerialEnv: the next reset without group seeds resets slot i with seed + i.
        self._pending_seed = None if seed is None else int(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in getattr(self, "envs", ()):
            env.close()
        self.envs = []
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(num_envs={self.batch_size[0]}, share={self.share!r}, "
                f"observation_keys={list(self._observation_keys)})")


def _space_shapes(space: gymnasium.Space) -> Any:
    """The shapes and dtypes that a batch of a space's values has (bounds aside): equal for slots that stack."""
    if isinstance(space, gymnasium.spaces.Dict):
        return {key: _space_shapes(value) for key, value in space.spaces.items()}
    return (tuple(space.shape or ()), np.dtype(space.dtype) if space.dtype is not None else None)
