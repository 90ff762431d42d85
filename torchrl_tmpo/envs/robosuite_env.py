"""robosuite manipulation tasks as TorchRL envs with reproducible, seedable resets.

TorchRL has no robosuite wrapper, so an env is built in three layers::

    torchrl.envs.GymWrapper                 # specs, TensorDicts, partial steps, batching
      RobosuiteGymAdapter (gymnasium.Wrapper, this module)
        robosuite.wrappers.GymWrapper       # flattens the observation dict into one vector
          robosuite MujocoEnv               # robosuite.make(env_name, robots=..., seed=...)

The TorchRL side is TorchRL's own ``GymWrapper``, unmodified, with an info-dict reader for
``"success"``: no TorchRL method is overridden. The fixes live one level down, in a small
gymnasium wrapper, because they are gym-level semantics that robosuite's ``GymWrapper`` gets
wrong for RL with shared resets:

* ``reset(seed=s)`` is reproducible. robosuite 1.5.2 draws all reset randomness (the robot's
  ``initialization_noise`` in ``Robot.reset``, object placements in the env's
  ``placement_initializer`` samplers, and on hard resets the objects of the model, e.g.
  Lift's cube size) from one ``numpy.random.Generator``, ``env.rng``, created in
  ``MujocoEnv.__init__`` from the construction ``seed`` and handed *by reference* to the
  robots, samplers and objects. robosuite's ``GymWrapper.reset(seed=)`` only seeds the global
  ``np.random``, which none of them reads. The adapter instead overwrites the state of that one
  shared generator in place (``env.rng.bit_generator.state = ...``), so every holder sees the
  reseed; it leaves the global ``np.random`` alone. Any sampler that holds a generator of its
  own (a user-supplied ``placement_initializer``) is reseeded too, from a child seed.
* The horizon ends an episode as ``truncated`` (robosuite reports it as its only ``done``);
  a task's own termination (e.g. Wipe) stays ``terminated``.
* ``info["success"]`` (``env._check_success()``) is reported on every reset and step.

What a reset seed determines (measured on Lift/Panda, see tests/test_robosuite_env.py):

* ``hard_reset=False`` (default; a reset takes ~2 ms): the model is built once, at
  construction, from ``seed``; ``reset(seed=s)`` then determines the robot noise and the
  object placement bitwise, whatever the env did before. Model-level randomization (Lift's
  cube size) is the construction seed's: two envs built with different ``seed`` differ after
  the same ``reset(seed=s)``. So envs that must share resets are built with the same ``seed``
  (:func:`robosuite_group_env` does so).
* ``hard_reset=True`` (~0.2-0.8 s a reset): every reset rebuilds the model from the reseeded
  generator, so ``reset(seed=s)`` alone determines everything, construction seed included.

Not reseeded: robosuite's observation corrupters and delayers (off by default) draw from the
global ``np.random``.
"""

from __future__ import annotations

import functools
import importlib.util
import warnings
from typing import Any

import gymnasium
import numpy as np
import torch
from torchrl.data import Categorical
from torchrl.envs import GymWrapper, ParallelEnv, SerialEnv, default_info_dict_reader

from torchrl_tmpo.envs.shared_reset import grouped_env

__all__ = [
    "HAS_ROBOSUITE",
    "SUCCESS_KEY",
    "RobosuiteGymAdapter",
    "import_robosuite",
    "reseed_robosuite",
    "robosuite_env",
    "robosuite_group_env",
]

# find_spec, not import: importing robosuite takes ~1 s and logs warnings.
HAS_ROBOSUITE = importlib.util.find_spec("robosuite") is not None

SUCCESS_KEY = "success"
_INSTALL_HINT = "pip install 'torchrl-tmpo[robotics]'"
# Rendering and cameras off: state-based control only, and no GL context is needed.
_NO_RENDERING = {"has_renderer": False, "has_offscreen_renderer": False, "use_camera_obs": False}
_BOX_CAST_WARNING = ".*precision lowered by casting to float32"


def import_robosuite():
    """robosuite and its GymWrapper, imported on first use (importing robosuite takes ~1 s and logs warnings).

    Raises:
        ImportError: without robosuite 1.5.2 and h5py, saying how to install them.
    """
    try:
        import robosuite
        from robosuite.wrappers import GymWrapper as RobosuiteGymWrapper  # needs h5py
    except ImportError as error:
        raise ImportError(
            f"robosuite_env needs robosuite 1.5.2 (and h5py): {_INSTALL_HINT}. ({error})"
        ) from error
    return robosuite, RobosuiteGymWrapper


def _samplers(sampler) -> list:
    """A placement sampler and, for a SequentialCompositeSampler, all its nested samplers."""
    found = [sampler]
    for child in getattr(sampler, "samplers", {}).values():
        found += _samplers(child)
    return found


def reseed_robosuite(env, seed: int) -> None:
    """Reseeds, in place, every generator a robosuite env's next reset draws from.

    Args:
        env: a robosuite ``MujocoEnv`` (``robosuite.make``'s result, not a wrapper).
        seed: the reset seed; the same seed gives the same next reset.
    """
    # In place: robots, samplers and objects hold this very generator object.
    env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
    sampler = getattr(env, "placement_initializer", None)
    if sampler is None:
        return
    # Generators of their own (e.g. a user-supplied sampler's), once each, from child seeds.
    generators = {id(s.rng): s.rng for s in _samplers(sampler) if getattr(s, "rng", None) is not None}
    own = [rng for rng in generators.values() if rng is not env.rng]
    for rng, child in zip(own, np.random.SeedSequence(seed).spawn(len(own))):
        rng.bit_generator.state = np.random.default_rng(child).bit_generator.state


class RobosuiteGymAdapter(gymnasium.Wrapper):
    """Makes robosuite's ``GymWrapper`` reseedable, with truncation at the horizon and success.

    Args:
        env: a ``robosuite.wrappers.GymWrapper`` (its ``.env`` is the robosuite ``MujocoEnv``).
    """

    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        self.robosuite_env = env.env

    def _info(self) -> dict[str, np.ndarray]:
        # [1]-shaped, like TorchRL's done entries.
        return {SUCCESS_KEY: np.array([bool(self.robosuite_env._check_success())])}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        if seed is not None:
            reseed_robosuite(self.robosuite_env, int(seed))
        # No seed downwards: robosuite's GymWrapper would only reseed the global np.random.
        obs, _ = self.env.reset()
        return obs, self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward, done, _, info = self.env.step(action)
        env = self.robosuite_env
        # robosuite's done is the horizon (plus a task's own termination, e.g. Wipe's).
        truncated = bool(done) and env.timestep >= env.horizon
        return obs, reward, bool(done) and not truncated, truncated, {**info, **self._info()}


def robosuite_env(
    env_name: str = "Lift",
    robots: str | list[str] = "Panda",
    seed: int | None = 0,
    hard_reset: bool = False,
    keys: list[str] | None = None,
    horizon: int = 1000,
    **kwargs: Any,
) -> GymWrapper:
    """A robosuite task as a TorchRL ``GymWrapper`` with reproducible ``reset(seed=...)``.

    Entries: ``"observation"`` (the flattened ``keys``, float32), ``"action"`` (in [-1, 1]),
    ``"reward"``, ``"done"`` / ``"terminated"`` / ``"truncated"`` (the horizon truncates) and
    ``"success"`` ([1] bool, robosuite's ``_check_success()``) on every reset and step. See the
    module docstring for what a reset seed determines.

    Args:
        env_name: a robosuite environment ("Lift", "Stack", "Door", ...).
        robots: the robot(s), e.g. "Panda".
        seed: robosuite's construction seed (the model, e.g. Lift's cube size, with
            ``hard_reset=False``, and the resets that are not given a seed); None: unseeded.
        hard_reset: rebuild the model at every reset (slow; see the module docstring).
        keys: the observation keys to concatenate; None: the object state then each robot's
            proprioception (robosuite's default).
        horizon: env steps before the episode is truncated.
        **kwargs: passed to ``robosuite.make`` (e.g. ``control_freq``, ``reward_shaping``).

    Returns:
        The TorchRL env (batch size ``[]``).

    Raises:
        ImportError: robosuite or h5py is not installed.

    Examples:
        >>> import torch
        >>> env = robosuite_env("Lift", seed=0, horizon=20)
        >>> first = env.reset(seed=3)["observation"]
        >>> _ = env.rollout(5)  # random actions move the robot and the cube
        >>> torch.equal(first, env.reset(seed=3)["observation"])
        True
        >>> env.observation_spec["observation"].shape, env.action_spec.shape, env.reset()["success"]
        (torch.Size([60]), torch.Size([7]), tensor([False]))
        >>> env.close()
    """
    robosuite, RobosuiteGymWrapper = import_robosuite()
    clashing = sorted(set(kwargs) & set(_NO_RENDERING))
    if clashing:
        raise ValueError(f"robosuite_env runs without rendering or cameras; do not pass {clashing}.")
    env = robosuite.make(env_name, robots=robots, seed=seed, hard_reset=hard_reset, horizon=horizon,
                         **_NO_RENDERING, **kwargs)
    with warnings.catch_warnings():
        # robosuite's GymWrapper builds float32 Boxes from float64 bounds; float32 is what we want.
        warnings.filterwarnings("ignore", message=_BOX_CAST_WARNING)
        gym_env = RobosuiteGymWrapper(env, keys=keys)
    torchrl_env = GymWrapper(RobosuiteGymAdapter(gym_env))
    success_spec = Categorical(2, shape=(1,), dtype=torch.bool)
    torchrl_env.set_info_dict_reader(default_info_dict_reader([SUCCESS_KEY], spec=[success_spec]))
    return torchrl_env


def robosuite_group_env(
    num_groups: int, group_size: int, backend: str = "serial", **robosuite_kwargs: Any
) -> SerialEnv | ParallelEnv:
    """``num_groups * group_size`` robosuite envs whose groups share resets (GroupedCollector).

    Every slot is built with the same construction ``seed`` (so with ``hard_reset=False`` they
    share one model) and :class:`~torchrl_tmpo.collectors.GroupedCollector` resets the K slots
    of a group with one seed (``list_of_kwargs``): the slots of a group start bitwise-identical.
    A slot's step error names the slot (:func:`~torchrl_tmpo.envs.shared_reset.grouped_env`).

    Args:
        num_groups: G.
        group_size: K (>= 2).
        backend: ``"serial"`` (one process) or ``"parallel"`` (one worker process per slot).
        **robosuite_kwargs: passed to :func:`robosuite_env` (``seed`` defaults to 0).

    Returns:
        A ``SerialEnv`` / ``ParallelEnv`` of batch ``[G * K]`` (slot ``g * K + k``).

    Raises:
        ValueError: ``seed=None`` without ``hard_reset=True`` (the slots would get different
            models), or a bad ``group_size`` / ``backend``.
        ImportError: robosuite or h5py is not installed.
    """
    import_robosuite()  # fail here, not in a worker
    robosuite_kwargs.setdefault("seed", 0)
    if robosuite_kwargs["seed"] is None and not robosuite_kwargs.get("hard_reset", False):
        raise ValueError(
            "robosuite_group_env needs an integer seed with hard_reset=False: the slots of a group share "
            "one model only when they are built with the same seed."
        )
    # A partial of a module-level function pickles to ParallelEnv workers.
    return grouped_env(functools.partial(robosuite_env, **robosuite_kwargs), num_groups, group_size,
                       backend=backend)
