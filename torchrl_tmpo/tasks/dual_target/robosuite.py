"""Dual-target placement on robosuite: a Panda arm puts a cube on either of two table regions.

robosuite's ``Lift`` scene (Panda, OSC_POSE arm controller at ``control_freq`` 20, a 4 cm cube
on a table whose top is at z = 0.8) turned into a placement task, registered as the robosuite
env ``"DualTargetLift"``. Seen from the robot (``+y`` is its left)::

        LEFT region           cube start           RIGHT region
     y = start + 0.15           (0, 0)           y = start - 0.25

Same design as the Fetch task (:mod:`torchrl_tmpo.tasks.dual_target.fetch`): LEFT is closer,
success is the cube resting on the table (its centre at most 1 cm above its resting height)
within ``distance_threshold`` (5 cm) of either region's centre in the table plane, the episode
then ends (``terminated``), the episode reward is computed by the collector
(:class:`~torchrl_tmpo.rewards.SuccessEfficiencyReward`), and ``block_left=True`` puts a
fixed 10 x 10 x 6 cm box on the LEFT region so that the cube cannot be placed there. The
reached region is recomputed for evaluation from the recorded cube position
(:func:`~torchrl_tmpo.tasks.dual_target.fetch.reached_target` with :func:`robosuite_goal_positions`).

Observation (11 values): cube position ``[0:3]``, end-effector position ``[3:6]``, finger
positions ``[6:8]`` and the cube relative to the end-effector ``[8:11]``. No quaternion: the
cube's yaw is drawn at random in every reset and the controller ignores it, so in a few dozen
demonstrations it names the episode (and so the region the demonstration chose), a feature a
BC policy latches onto. With the quaternions the SFT policy placed the cube in 0.27 of its
episodes (one executed action per chunk, noise 0.1, tuning seed 100), with these 11 values in
0.69 (0.86 executing two actions per chunk). Action: robosuite's ``[-1, 1]^7``
(OSC_POSE deltas of up to 5 cm / 0.5 rad, then the gripper: -1 open, +1 close). Resets: the
cube's start is uniform within ``start_range`` (2 cm) of the table centre; built with one
construction seed, the same reset seed gives the same state (shared resets,
:func:`~torchrl_tmpo.envs.robosuite_env`).
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_tmpo.tasks.dual_target.fetch import (
    TARGET_LEFT,
    TARGET_NONE,
    TARGET_RIGHT,
    chunked_scripted_demonstrations,
    target_at,
)
from torchrl_tmpo.envs.robosuite_env import robosuite_env
from torchrl_tmpo.envs.shared_reset import grouped_env

__all__ = [
    "DUAL_TARGET_LIFT",
    "ROBOSUITE_GOAL_OFFSETS",
    "ROBOSUITE_OBSERVATION_KEYS",
    "dual_target_robosuite_demonstrations",
    "dual_target_robosuite_env",
    "make_dual_target_robosuite",
    "register_dual_target_lift",
    "robosuite_goal_positions",
    "robosuite_target_at",
    "scripted_robosuite_episode",
]

DUAL_TARGET_LIFT = "DualTargetLift"
ROBOSUITE_BLOCK_START = (0.0, 0.0)
ROBOSUITE_GOAL_OFFSETS = {TARGET_LEFT: (0.0, 0.15), TARGET_RIGHT: (0.0, -0.25)}
ROBOSUITE_OBSERVATION_KEYS = ["cube_pos", "robot0_eef_pos", "robot0_gripper_qpos", "gripper_to_cube_pos"]
ROBOSUITE_ACTION_DIM = 7
_OBSTACLE_HALF_SIZE = (0.05, 0.05, 0.03)
_TABLE_TOP_Z = 0.8
CUBE_POSITION, EEF_POSITION, FINGERS = slice(0, 3), slice(3, 6), slice(6, 8)
_registered: dict[str, type] = {}


def robosuite_goal_positions() -> dict[int, np.ndarray]:
    """The two regions' world ``(x, y)`` centres (LEFT and RIGHT)."""
    return {t: np.asarray(ROBOSUITE_BLOCK_START) + np.asarray(o) for t, o in ROBOSUITE_GOAL_OFFSETS.items()}


def robosuite_target_at(cube_position: np.ndarray, rest_height: float, threshold: float = 0.05) -> int:
    """The region a cube at ``cube_position`` ``[3]`` rests on (:data:`TARGET_NONE` if none)."""
    return target_at(cube_position, rest_height, threshold, goals=robosuite_goal_positions())


def register_dual_target_lift() -> type:
    """Defines (once) and returns the robosuite env class ``DualTargetLift`` (registered by name).

    Raises:
        ImportError: robosuite is not installed.
    """
    if DUAL_TARGET_LIFT in _registered:
        return _registered[DUAL_TARGET_LIFT]
    from torchrl_tmpo.envs.robosuite_env import import_robosuite

    import_robosuite()
    from robosuite.environments.manipulation.lift import Lift
    from robosuite.models.objects import BoxObject
    from robosuite.models.tasks import ManipulationTask

    class DualTargetLift(Lift):
        """Lift's scene with two placement regions; success at either; ends on success."""

        def __init__(self, *args, block_left: bool = False, start_range: float = 0.02,
                     distance_threshold: float = 0.05, **kwargs) -> None:
            self.block_left, self.start_range, self.distance_threshold = block_left, start_range, distance_threshold
            super().__init__(*args, **kwargs)

        def _load_model(self) -> None:
            super()._load_model()
            self.placement_initializer.x_range = [-self.start_range, self.start_range]
            self.placement_initializer.y_range = [-self.start_range, self.start_range]
            if not self.block_left:
                return
            obstacle = BoxObject(name="left_obstacle", size=list(_OBSTACLE_HALF_SIZE), rgba=[0.3, 0.3, 0.3, 1],
                                 joints=None)
            x, y = robosuite_goal_positions()[TARGET_LEFT]
            obstacle.get_obj().set("pos", f"{x} {y} {_TABLE_TOP_Z + _OBSTACLE_HALF_SIZE[2]}")
            self.model = ManipulationTask(mujoco_arena=self.model.mujoco_arena,
                                          mujoco_robots=[robot.robot_model for robot in self.robots],
                                          mujoco_objects=[self.cube, obstacle])

        @property
        def rest_height(self) -> float:
            return _TABLE_TOP_Z + float(self.cube.size[2])

        def _check_success(self) -> bool:
            cube = np.asarray(self.sim.data.body_xpos[self.cube_body_id])
            return robosuite_target_at(cube, self.rest_height, self.distance_threshold) != TARGET_NONE

        def reward(self, action=None) -> float:  # the collector scores episodes (SuccessEfficiencyReward)
            return float(self._check_success())

        def _post_action(self, action):
            reward, done, info = super()._post_action(action)
            self.done = done or self._check_success()
            return reward, self.done, info

    _registered[DUAL_TARGET_LIFT] = DualTargetLift
    return DualTargetLift


def make_dual_target_robosuite(block_left: bool = False, max_episode_steps: int = 60, seed: int = 0, **kwargs):
    """One dual-target robosuite env as a TorchRL ``GymWrapper`` (see :func:`robosuite_env`).

    Examples:
        >>> env = make_dual_target_robosuite(max_episode_steps=5)
        >>> td = env.reset(seed=1)
        >>> td["observation"].shape, env.action_spec.shape, td["success"].item()
        (torch.Size([11]), torch.Size([7]), False)
        >>> env.close()
    """
    register_dual_target_lift()
    return robosuite_env(DUAL_TARGET_LIFT, seed=seed, horizon=max_episode_steps, keys=ROBOSUITE_OBSERVATION_KEYS,
                         block_left=block_left, **kwargs)


def dual_target_robosuite_env(num_envs: int, *, block_left: bool = False, max_episode_steps: int = 60,
                              group_size: int = 8, backend: str = "serial"):
    """``num_envs`` dual-target robosuite envs whose groups of ``group_size`` share resets.

    Every slot is built with construction seed 0 (one model); the
    :class:`~torchrl_tmpo.collectors.GroupedCollector` resets a group's slots with one seed.
    """
    if num_envs % group_size:
        raise ValueError(f"num_envs ({num_envs}) must be a multiple of group_size ({group_size}).")
    register_dual_target_lift()
    make_env = functools.partial(make_dual_target_robosuite, block_left, max_episode_steps)
    return grouped_env(make_env, num_envs // group_size, group_size, backend=backend)


def _robosuite_action(obs: np.ndarray, phase: dict, goal_xy: np.ndarray, rest_height: float) -> np.ndarray:
    """One step of the scripted OSC pick-and-place controller (``phase`` carries its state)."""
    cube, eef = obs[CUBE_POSITION], obs[EEF_POSITION]
    carry_height = rest_height + 0.08
    gain = 1.0 / 0.05 * 0.8  # OSC moves at most 5 cm per step; a slightly damped approach

    def towards(target, gripper):
        return np.concatenate([np.clip(gain * (target - eef), -1.0, 1.0), np.zeros(3), [gripper]])

    if phase["name"] == "approach":
        above = np.array([*cube[:2], cube[2] + 0.06])
        if np.linalg.norm(eef[:2] - cube[:2]) < 0.01 and abs(eef[2] - above[2]) < 0.02:
            phase["name"] = "descend"
        else:
            return towards(above, -1.0)
    if phase["name"] == "descend":
        if eef[2] - cube[2] < 0.005:
            phase["name"], phase["closing"] = "grasp", 0
        else:
            return towards(np.array([*cube[:2], cube[2] - 0.01]), -1.0)
    if phase["name"] == "grasp":
        phase["closing"] += 1
        if phase["closing"] > 5:
            phase["name"] = "carry"
        else:
            return towards(np.array([*cube[:2], cube[2] - 0.01]), 1.0)
    if phase["name"] == "carry":
        if np.linalg.norm(cube[:2] - goal_xy) < 0.01:
            phase["name"] = "lower"
        else:
            lift = cube[2] < carry_height - 0.03 and np.linalg.norm(cube[:2] - goal_xy) > 0.05
            offset = eef - cube  # carry the cube, not the hand, to the region
            target = np.array([*eef[:2], carry_height + offset[2]]) if lift else \
                np.array([*(goal_xy + offset[:2]), carry_height + offset[2]])
            return towards(target, 1.0)
    offset = eef - cube
    return towards(np.array([*(goal_xy + offset[:2]), rest_height + offset[2] - 0.01]), 1.0)


def scripted_robosuite_episode(env, target: int, *, seed: int, rng: np.random.Generator | None = None,
                               action_noise: float = 0.0, goal_jitter: float = 0.0) -> dict:
    """One episode of the state-based pick-and-place controller to ``target`` (LEFT or RIGHT).

    Args:
        env: a TorchRL dual-target robosuite env (:func:`make_dual_target_robosuite`).
        target: :data:`TARGET_LEFT` or :data:`TARGET_RIGHT`.
        seed: the reset seed.
        rng: for the noise and the jitter (needed when either is non-zero).
        action_noise: std of Gaussian noise added to the translation and gripper actions.
        goal_jitter: half-width of a uniform jitter of the placement point (per episode).

    Returns:
        ``{"observations": [T, 11] (before each step), "actions": [T, 7], "next_observations": [T, 11]
        (after each step), "step_success": [T] bool, "success": bool, "target": int (TARGET_NONE if
        none), "steps": T}``.
    """
    if target not in (TARGET_LEFT, TARGET_RIGHT):
        raise ValueError(f"target must be TARGET_LEFT ({TARGET_LEFT}) or TARGET_RIGHT ({TARGET_RIGHT}), got {target!r}.")
    if (action_noise or goal_jitter) and rng is None:
        raise ValueError("scripted_robosuite_episode needs an rng for a non-zero action_noise or goal_jitter.")
    base = env._env.env.env  # TorchRL GymWrapper -> RobosuiteGymAdapter -> robosuite GymWrapper -> DualTargetLift
    td = env.reset(seed=seed)
    rest_height = base.rest_height
    goal_xy = robosuite_goal_positions()[target] + (rng.uniform(-goal_jitter, goal_jitter, 2) if goal_jitter else 0.0)
    phase, observations, actions, next_observations, step_success = {"name": "approach"}, [], [], [], []
    while True:
        obs = td["observation"].double().numpy()
        action = _robosuite_action(obs, phase, goal_xy, rest_height)
        if action_noise:
            action[[0, 1, 2, 6]] += action_noise * rng.normal(size=4)
            action = np.clip(action, -1.0, 1.0)
        observations.append(obs)
        actions.append(action)
        td = env.step(td.set("action", torch.as_tensor(action, dtype=torch.float32)))["next"]
        next_observations.append(td["observation"].double().numpy())
        step_success.append(bool(td["success"].item()))
        if td["done"].item():
            break
    success = step_success[-1]
    cube = next_observations[-1][CUBE_POSITION]
    return {"observations": np.stack(observations), "actions": np.stack(actions),
            "next_observations": np.stack(next_observations), "step_success": np.array(step_success),
            "success": success, "target": robosuite_target_at(cube, rest_height) if success else TARGET_NONE,
            "steps": len(actions)}


def dual_target_robosuite_demonstrations(
    episodes_per_target: int, *, horizon: int, seed: int = 0, max_episode_steps: int = 60,
    action_noise: float = 0.1, goal_jitter: float = 0.02,
) -> TensorDict:
    """Chunked BC data from scripted LEFT and RIGHT robosuite episodes (the Fetch layout, A = 7)."""
    env = make_dual_target_robosuite(False, max_episode_steps)
    try:
        return chunked_scripted_demonstrations(
            env, scripted_robosuite_episode, episodes_per_target, horizon=horizon, action_dim=ROBOSUITE_ACTION_DIM,
            seed=seed, action_noise=action_noise, goal_jitter=goal_jitter,
        )
    finally:
        env.close()
