"""MetaWorld (v3) tasks as a :class:`~torchrl_tmpo.envs.GymnasiumGroupEnv` with cloned resets.

MetaWorld's ``SawyerXYZEnv.reset`` ignores its ``seed`` argument: the task variant (goal and
object positions, the "rand vec") comes from a task set by ``set_task`` or from the env's
``np_random``. :class:`MetaWorldTaskEnv` makes ``reset(seed=s)`` pick the variant of ``s``
deterministically, and :func:`metaworld_group_env` shares a group's reset by cloning the
state of the group's first slot into the others (:func:`get_metaworld_state` /
:func:`set_metaworld_state`), which also runs one (costly: 2 x 50 hand-settling steps) reset
per group instead of K.

What defines a MetaWorld episode, and is cloned (found by diffing a clone against a plain
env over all 50 v3 tasks: each item below is needed by some task):

* the MuJoCo state, bitwise: ``mujoco.mj_getState`` / ``mj_setState`` with
  ``mjSTATE_INTEGRATION`` (time, qpos, qvel, act, the solver warm start, ctrl, mocap pose,
  applied forces, equality activations, plugin and user data), then ``mj_forward`` (contact
  and constraint sizes consistent with the state);
* then every array field of ``mjData`` whose shape matches the source's, bitwise (derived
  quantities: body / geom / site poses, ...; and the warm start, which ``mj_forward``
  rewrites): the reset observation of several tasks (dial-turn, window-open, door-lock, ...)
  reads poses that are stale w.r.t. the state, because their ``reset_model`` edits the
  model or ``qpos`` after the last ``mj_forward``; a fresh ``mj_forward`` would differ;
* the model fields that ``reset_model`` edits per variant: ``body_pos``, ``body_quat``,
  ``site_pos``, ``site_quat`` (reach's goal site, button-press's box body, ...);
* every instance attribute of the unwrapped env that holds plain data (numpy arrays and
  scalars, Python numbers, bools, strings, None, and tuples / lists / dicts of those),
  deep-copied. For ``reach-v3`` the per-episode ones are ``curr_path_length``,
  ``_last_rand_vec``, ``_target_pos``, ``obj_init_pos``, ``obj_init_angle``, ``init_tcp``,
  ``maxReachDist``, ``_prev_obs`` (the frame-stacked previous observation),
  ``_last_stable_obs`` and ``_did_see_sim_exception``; other tasks add their own
  (``objHeight``, ``maxPushDist``, ...), which the generic rule covers;
* except the attributes that are views of the simulator's arrays, which are re-created as
  the same views of the target's arrays: e.g. ``init_left_pad = get_body_com("leftpad")``
  is a live view of ``data.xpos`` that the rewards of pick-place, push-back, sweep, ...
  read as the *current* pad position; a copy would freeze it.

Not cloned: the random generators (``np_random``, the spaces' generators: they only drive
the next unseeded reset), the renderer, and objects (model, data, spaces).
"""

from __future__ import annotations

import copy
import importlib.util
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_tmpo.envs.gymnasium_group_env import SHARE_CLONE, GymnasiumGroupEnv

# The robotics extra is optional, and metaworld imports MuJoCo: both are imported on first use
# (_metaworld, _mujoco), never when this module is imported.
HAS_METAWORLD = importlib.util.find_spec("metaworld") is not None and importlib.util.find_spec("mujoco") is not None

__all__ = [
    "HAS_METAWORLD",
    "MetaWorldEnvFactory",
    "MetaWorldExpertPolicy",
    "MetaWorldState",
    "MetaWorldTaskEnv",
    "get_metaworld_state",
    "metaworld_expert_policy",
    "metaworld_group_env",
    "metaworld_observation",
    "set_metaworld_state",
]

# Model fields that the tasks' reset_model rewrites (goal sites, object bodies).
_MODEL_FIELDS = ("body_pos", "body_quat", "site_pos", "site_quat")
_PLAIN_TYPES = (np.ndarray, np.generic, bool, int, float, complex, str, bytes, type(None))
_VIEW_OWNERS = ("data", "model")  # the env attributes holding the simulator's arrays


def _require_metaworld() -> None:
    if not HAS_METAWORLD:
        raise ImportError("the MetaWorld adapter needs metaworld: pip install 'torchrl-tmpo[robotics]'.")


def _metaworld():
    _require_metaworld()
    import metaworld

    return metaworld


def _mujoco():
    _require_metaworld()
    import mujoco

    return mujoco


def _all_v3_environments() -> dict:
    _require_metaworld()
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return ALL_V3_ENVIRONMENTS


def _is_plain(value: Any) -> bool:
    """Plain data (arrays, scalars, containers of those): episode state, safe to deep-copy."""
    if isinstance(value, _PLAIN_TYPES):
        return True
    if isinstance(value, (tuple, list)):
        return all(_is_plain(item) for item in value)
    if isinstance(value, dict):
        return all(isinstance(key, str) and _is_plain(item) for key, item in value.items())
    return False


def _physics_spec() -> int:
    # Everything mj_step reads: full physics, user inputs (ctrl, mocap, applied forces), warm start.
    return int(_mujoco().mjtState.mjSTATE_INTEGRATION)


_ARRAY_FIELDS: dict[type, tuple[str, ...]] = {}  # MjData / MjModel -> names of its array fields


def _array_fields(struct: Any) -> dict[str, np.ndarray]:
    """The numpy array fields of an MjData / MjModel (names found once per type)."""
    kind = type(struct)
    if kind not in _ARRAY_FIELDS:
        names = []
        for name in dir(struct):
            if name.startswith("_"):
                continue
            try:
                value = getattr(struct, name)
            except Exception:  # some accessors need arguments or a plugin
                continue
            if isinstance(value, np.ndarray):
                names.append(name)
        _ARRAY_FIELDS[kind] = tuple(names)
    return {name: getattr(struct, name) for name in _ARRAY_FIELDS[kind]}


@dataclass(frozen=True)
class _View:
    """An attribute that views ``getattr(getattr(env, owner), field)`` (owner: "data" / "model")."""

    owner: str
    field: str
    offset: int  # bytes
    shape: tuple[int, ...]
    strides: tuple[int, ...]


@dataclass(frozen=True)
class MetaWorldState:
    """What :func:`get_metaworld_state` reads (copies), see the module docstring."""

    physics: np.ndarray  # mj_getState(mjSTATE_INTEGRATION)
    data: dict[str, np.ndarray]  # every array field of mjData
    model: dict[str, np.ndarray]  # _MODEL_FIELDS
    attributes: dict[str, Any]  # plain-data attributes of the unwrapped env, deep-copied
    views: dict[str, _View]  # attributes that view the simulator's arrays


def _locate_view(value: np.ndarray, owners: dict[str, dict[str, np.ndarray]]) -> _View | None:
    """Where a view of a simulator array points, or None (not a view of one)."""
    address = value.__array_interface__["data"][0]
    for owner, fields in owners.items():
        for field, array in fields.items():
            start = array.__array_interface__["data"][0]
            if array.nbytes and start <= address < start + array.nbytes:
                return _View(owner, field, address - start, value.shape, value.strides)
    return None


def get_metaworld_state(env: gymnasium.Env) -> MetaWorldState:
    """The state that defines a MetaWorld episode (see the module docstring), as copies."""
    base = env.unwrapped
    physics = np.empty(_mujoco().mj_stateSize(base.model, _physics_spec()), dtype=np.float64)
    _mujoco().mj_getState(base.model, base.data, physics, _physics_spec())
    data_fields = _array_fields(base.data)
    attributes, views = {}, {}
    owners = None  # the simulator's arrays, listed only when an attribute is a view
    for name, value in vars(base).items():
        if not _is_plain(value):
            continue
        if isinstance(value, np.ndarray) and value.base is not None:
            owners = owners or {owner: _array_fields(getattr(base, owner)) for owner in _VIEW_OWNERS}
            location = _locate_view(value, owners)
            if location is not None:
                views[name] = location
                continue
        attributes[name] = copy.deepcopy(value)
    return MetaWorldState(
        physics=physics,
        data={name: array.copy() for name, array in data_fields.items()},
        model={name: getattr(base.model, name).copy() for name in _MODEL_FIELDS},
        attributes=attributes,
        views=views,
    )


def set_metaworld_state(env: gymnasium.Env, state: MetaWorldState) -> None:
    """Writes a :func:`get_metaworld_state` state into ``env`` (nothing aliases the state or its source)."""
    base = env.unwrapped
    for name, value in state.attributes.items():
        setattr(base, name, copy.deepcopy(value))
    for name, value in state.model.items():
        getattr(base.model, name)[:] = value
    _mujoco().mj_setState(base.model, base.data, state.physics, _physics_spec())
    _mujoco().mj_forward(base.model, base.data)  # contacts / constraints consistent with the state
    # Then the source's arrays bitwise: the (possibly stale) poses the reset observation read,
    # and the warm start mj_forward rewrote (else the next mj_step drifts in the last bits).
    for name, array in _array_fields(base.data).items():
        source = state.data[name]
        if array.shape == source.shape:
            array[...] = source
    for name, view in state.views.items():
        array = getattr(getattr(base, view.owner), view.field)
        setattr(base, name, np.ndarray(view.shape, array.dtype, buffer=array, offset=view.offset,
                                       strides=view.strides))


def metaworld_observation(env: gymnasium.Env) -> np.ndarray:
    """The observation ``reset`` returns, rebuilt from the env's current state without side effects.

    ``SawyerXYZEnv.reset`` returns ``[now, now, goal]`` and keeps ``now`` as its previous frame
    (``_prev_obs``), so after a clone the observation is ``[now, _prev_obs, goal]``.
    """
    base = env.unwrapped
    now = base._get_curr_obs_combined_no_goal()
    goal = base._get_pos_goal()
    if base._partially_observable:
        goal = np.zeros_like(goal)
    return np.hstack((now, base._prev_obs, goal)).astype(np.float64)


class MetaWorldTaskEnv(gymnasium.Wrapper):
    """A MetaWorld task whose ``reset(seed=s)`` gives the variant of ``s`` deterministically.

    With ``tasks`` (e.g. MT1's 50 goals), seed s selects ``tasks[s % len(tasks)]``; without, the
    variant is sampled from the env's generator seeded with s (any number of variants). A
    reset without a seed continues the env's generator (a random task, or a new sample).
    Holds no episode state of its own (clones of the unwrapped env are complete).
    """

    def __init__(self, env: gymnasium.Env, tasks: list | None = None) -> None:
        super().__init__(env)
        self.tasks = tasks

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        base = self.env.unwrapped
        if seed is not None:
            base.seed(seed)  # np_random and the spaces' generators
        if self.tasks:
            index = seed % len(self.tasks) if seed is not None else int(base.np_random.integers(len(self.tasks)))
            base.set_task(self.tasks[index])
        return self.env.reset(options=options)


class MetaWorldEnvFactory:
    """Builds one MetaWorld task env (picklable, for TorchRL's multi-process collectors).

    Args:
        task_name: a MetaWorld v3 task, e.g. ``"reach-v3"``.

    Keyword Args:
        mt1_seed: None: each reset seed samples its own variant; an int: the variants are the 50
            goals of ``metaworld.MT1(task_name, seed=mt1_seed)`` (built once, here).
        max_episode_steps: the truncation horizon (MetaWorld's ``max_path_length``, default 500).
        terminate_on_success: end the episode (terminated) at the first success.
        reward_function_version: MetaWorld's ``"v2"`` (default) or ``"v1"`` rewards.
    """

    def __init__(
        self,
        task_name: str = "reach-v3",
        *,
        mt1_seed: int | None = None,
        max_episode_steps: int | None = None,
        terminate_on_success: bool = False,
        reward_function_version: str = "v2",
    ) -> None:
        _require_metaworld()
        if task_name not in _all_v3_environments():
            raise ValueError(f"unknown MetaWorld task {task_name!r}; v3 tasks: {sorted(_all_v3_environments())}.")
        self.task_name, self.max_episode_steps = task_name, max_episode_steps
        self.terminate_on_success, self.reward_function_version = terminate_on_success, reward_function_version
        self.tasks = None if mt1_seed is None else list(_metaworld().MT1(task_name, seed=mt1_seed).train_tasks)

    def __call__(self) -> gymnasium.Env:
        env = _all_v3_environments()[self.task_name](reward_function_version=self.reward_function_version)
        if self.tasks:
            env.set_task(self.tasks[0])  # goal observable (MT), frozen variant
        else:
            # What set_task does for an MT task, with a variant sampled at every reset from np_random.
            env._set_task_called = True
            env._partially_observable = False
            env._freeze_rand_vec, env.seeded_rand_vec = False, True
            env.seed(0)
        # set_task leaves the space built for the hidden goal; observations now carry the goal.
        env.__dict__.pop("sawyer_observation_space", None)
        env.observation_space = env.sawyer_observation_space
        if self.max_episode_steps is not None:
            env.max_path_length = self.max_episode_steps  # MetaWorld truncates at max_path_length
        if self.terminate_on_success:
            env = _metaworld().AutoTerminateOnSuccessWrapper(env)  # stateless
        return MetaWorldTaskEnv(env, self.tasks)


def metaworld_group_env(
    task_name: str = "reach-v3",
    num_groups: int = 1,
    group_size: int = 2,
    *,
    mt1_seed: int | None = None,
    max_episode_steps: int | None = None,
    terminate_on_success: bool = False,
    reward_function_version: str = "v2",
    device: torch.device | str = "cpu",
) -> GymnasiumGroupEnv:
    """A MetaWorld task as a GymnasiumGroupEnv of ``num_groups * group_size`` slots, ``share="clone"``.

    The K slots of a group start bitwise identical (the state listed in the module docstring is
    cloned from the group's first slot) and then evolve identically under identical actions;
    different seeds give different variants (goal / object positions). Observation:
    ``"observation"`` [N, 39] float64 (goal observable, as in MT benchmarks); ``"success"`` is
    MetaWorld's ``info["success"]``. Arguments: see :class:`MetaWorldEnvFactory`.

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("metaworld")  # the robotics extra is optional
        >>> from tensordict import TensorDict
        >>> env = metaworld_group_env("reach-v3", num_groups=2, group_size=2)
        >>> td = env.reset(TensorDict({"group_seed": torch.tensor([0, 0, 1, 1])}, [4]))
        >>> obs = td["observation"]
        >>> obs.shape, bool((obs[0] == obs[1]).all()), bool((obs[0, -3:] == obs[2, -3:]).all())
        (torch.Size([4, 39]), True, False)
        >>> env.close()
    """
    factory = MetaWorldEnvFactory(task_name, mt1_seed=mt1_seed, max_episode_steps=max_episode_steps,
                                  terminate_on_success=terminate_on_success,
                                  reward_function_version=reward_function_version)
    return GymnasiumGroupEnv(factory, num_groups * group_size, share=SHARE_CLONE, get_state=get_metaworld_state,
                             set_state=set_metaworld_state, get_observation=metaworld_observation, device=device)


class MetaWorldExpertPolicy(TensorDictModuleBase):
    """MetaWorld's scripted expert for a task, row by row on a TensorDict (``observation`` -> ``action``)."""

    def __init__(self, task_name: str, *, observation_key: str = "observation", action_key: str = "action") -> None:
        super().__init__()
        _require_metaworld()
        from metaworld.policies import ENV_POLICY_MAP

        if task_name not in ENV_POLICY_MAP:
            raise ValueError(f"MetaWorld has no scripted policy for {task_name!r}.")
        self.expert = ENV_POLICY_MAP[task_name]()
        self.observation_key, self.action_key = observation_key, action_key
        self.in_keys, self.out_keys = [observation_key], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observations = tensordict.get(self.observation_key).detach().cpu().numpy()
        flat = observations.reshape(-1, observations.shape[-1])
        # A copy of each row: the experts write into the observation they read (door-open's handle entry),
        # and on the CPU ``numpy()`` shares the TensorDict's memory.
        actions = np.stack([self.expert.get_action(row.copy()) for row in flat]).astype(np.float32)
        action = torch.from_numpy(actions.reshape(*observations.shape[:-1], -1))
        return tensordict.set(self.action_key, action.to(tensordict.device or "cpu"))


def metaworld_expert_policy(task_name: str = "reach-v3", **kwargs) -> MetaWorldExpertPolicy:
    """MetaWorld's scripted expert policy for ``task_name`` (see :class:`MetaWorldExpertPolicy`)."""
    return MetaWorldExpertPolicy(task_name, **kwargs)

