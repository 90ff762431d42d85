"""Dual-target placement on gymnasium-robotics Fetch: put the block on either of two goals.

The paper's real-robot experiment in simulation. gymnasium-robotics' ``FetchPickAndPlace``
scene (the Fetch arm, a 5 cm block on a table) with two goals on the table surface, seen from
the robot (``+y`` is its left)::

        LEFT goal            block start             RIGHT goal
     y = start + 0.15          (start)            y = start - 0.25

The LEFT goal is closer to the block's start (0.15 m against 0.25 m, about two Fetch steps of
at most 5 cm), so reaching it scores slightly more under ``0.9 * success + 0.1 * efficiency``
(:class:`~torchrl_tmpo.rewards.SuccessEfficiencyReward`, computed by the collector from
the recorded ``"success"``). Success: the block rests on the table (its centre at most 1 cm
above its resting height) with its centre within ``distance_threshold`` (5 cm, Fetch's own)
of either goal in the table plane; the episode then ends (``terminated``). ``block_left=True``
adds a box (10 x 10 x 6 cm) on the LEFT goal: the block can neither rest on the table within
5 cm of it (its centre stays >= 7.5 cm away) nor count on top of it (it would rest 6 cm too
high), so only RIGHT can succeed, physically.

Which goal was reached is not in the observation, the reward or the info: it is recomputed
for evaluation from the recorded block position (:func:`reached_target`).

Observation: Fetch's 25-value ``"observation"`` (gripper position ``[0:3]``, block position
``[3:6]``, their difference, finger positions, block rotation and velocities, gripper
velocities); no goal (both are fixed in the table frame). Action: Fetch's ``[-1, 1]^4`` (a
gripper displacement of up to 5 cm per axis, and the fingers), repeated ``action_repeat``
times per env step. Resets draw the block's start uniformly within ``start_range`` (2 cm,
:data:`FETCH_START_RANGE`) of its nominal start; the same reset seed gives the same start (shared
resets for groups). The shifted scene (scene OOD, for evaluation only) draws it within 5 cm
(:data:`FETCH_SHIFTED_START_RANGE`): starts no demonstration or training episode had.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import os
import tempfile

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict

from torchrl_tmpo.envs.shared_reset import HAS_GYMNASIUM_ROBOTICS, register_gymnasium_robotics

__all__ = [
    "DUAL_TARGET_FETCH_ID",
    "FETCH_GOAL_OFFSETS",
    "FETCH_SHIFTED_START_RANGE",
    "FETCH_START_RANGE",
    "FETCH_TARGET_NAMES",
    "TARGET_LEFT",
    "TARGET_NONE",
    "TARGET_RIGHT",
    "dual_target_fetch_demonstrations",
    "dual_target_fetch_env",
    "goal_positions",
    "make_dual_target_fetch",
    "reached_target",
    "scripted_fetch_episode",
]

TARGET_NONE, TARGET_LEFT, TARGET_RIGHT = 0, 1, 2
FETCH_TARGET_NAMES = {TARGET_LEFT: "LEFT", TARGET_RIGHT: "RIGHT"}
DUAL_TARGET_FETCH_ID = "torchrl_tmpo/DualTargetFetch-v0"
#: The block's nominal start (world x, y) and the goals' offsets from it (LEFT is +y, closer).
FETCH_BLOCK_START = (1.30, 0.75)
FETCH_GOAL_OFFSETS = {TARGET_LEFT: (0.0, 0.15), TARGET_RIGHT: (0.0, -0.25)}
FETCH_OBSTACLE_HALF_SIZE = (0.05, 0.05, 0.03)
FETCH_START_RANGE = 0.02
"""Half-width (m) of the square the block's start is drawn from, around its nominal start: demonstrations,
training and the in-distribution evaluation."""
FETCH_SHIFTED_START_RANGE = 0.05
"""The shifted scene's half-width (m), 2.5 times :data:`FETCH_START_RANGE`; fixed before any run of it."""
_TABLE_TOP_Z = 0.4
_REST_TOLERANCE = 0.01  # the block "rests" when its centre is at most this above its resting height
# Observation layout of Fetch (gymnasium-robotics MujocoFetchEnv._get_obs).
GRIP_POSITION, BLOCK_POSITION, FINGERS = slice(0, 3), slice(3, 6), slice(9, 11)

if HAS_GYMNASIUM_ROBOTICS:  # registered at import (module top level: TorchRL's workers see it too)
    if DUAL_TARGET_FETCH_ID not in gymnasium.registry:
        gymnasium.register(DUAL_TARGET_FETCH_ID, entry_point="torchrl_tmpo.tasks.dual_target.fetch:_make_fetch_core",
                           order_enforce=False, disable_env_checker=True)


def goal_positions(block_start=FETCH_BLOCK_START) -> dict[int, np.ndarray]:
    """The two goals' world ``(x, y)`` for a nominal block start (LEFT and RIGHT)."""
    return {target: np.asarray(block_start) + np.asarray(offset) for target, offset in FETCH_GOAL_OFFSETS.items()}


def _model_xml(block_left: bool) -> str:
    """The pick-and-place scene with two goal markers and, with ``block_left``, the obstacle."""
    import gymnasium_robotics

    assets = os.path.join(os.path.dirname(gymnasium_robotics.__file__), "envs", "assets")
    goals = goal_positions()
    markers = "".join(
        f'<site name="goal_{FETCH_TARGET_NAMES[t].lower()}" pos="{x} {y} {_TABLE_TOP_Z + 0.001}" size="0.05 0.001" '
        f'rgba="0 0.8 0 0.4" type="cylinder"></site>' for t, (x, y) in goals.items())
    hx, hy, hz = FETCH_OBSTACLE_HALF_SIZE
    lx, ly = goals[TARGET_LEFT]
    obstacle = (f'<body name="left_obstacle" pos="{lx} {ly} {_TABLE_TOP_Z + hz}"><geom name="left_obstacle" '
                f'size="{hx} {hy} {hz}" type="box" condim="3" rgba="0.3 0.3 0.3 1"></geom></body>') if block_left else ""
    return f"""<?xml version="1.0" encoding="utf-8"?>
<mujoco>
  <compiler angle="radian" coordinate="local" meshdir="{assets}/stls/fetch" texturedir="{assets}/textures"></compiler>
  <option timestep="0.002"><flag warmstart="enable"></flag></option>
  <include file="{assets}/fetch/shared.xml"></include>
  <worldbody>
    <geom name="floor0" pos="0.8 0.75 0" size="0.85 0.7 1" type="plane" condim="3" material="floor_mat"></geom>
    <body name="floor0" pos="0.8 0.75 0">
      <site name="target0" pos="0 0 0.5" size="0.02 0.02 0.02" rgba="1 0 0 0" type="sphere"></site>
    </body>
    <include file="{assets}/fetch/robot.xml"></include>
    <body pos="1.3 0.75 0.2" name="table0">
      <geom size="0.25 0.35 0.2" type="box" mass="2000" material="table_mat"></geom>
      {markers}
    </body>
    {obstacle}
    <body name="object0" pos="0.025 0.025 0.025">
      <joint name="object0:joint" type="free" damping="0.01"></joint>
      <geom size="0.025 0.025 0.025" type="box" condim="3" name="object0" material="block_mat" mass="2"></geom>
      <site name="object0" pos="0 0 0" size="0.02 0.02 0.02" rgba="1 0 0 1" type="sphere"></site>
    </body>
    <light directional="true" ambient="0.2 0.2 0.2" diffuse="0.8 0.8 0.8" specular="0.3 0.3 0.3" castshadow="false"
           pos="0 0 4" dir="0 0 -1" name="light0"></light>
  </worldbody>
  <actuator>
    <position ctrllimited="true" ctrlrange="0 0.2" joint="robot0:l_gripper_finger_joint" kp="30000"
              name="robot0:l_gripper_finger_joint" user="1"></position>
    <position ctrllimited="true" ctrlrange="0 0.2" joint="robot0:r_gripper_finger_joint" kp="30000"
              name="robot0:r_gripper_finger_joint" user="1"></position>
  </actuator>
</mujoco>
"""


def _model_path(block_left: bool) -> str:
    """The scene written once per content into the temp dir (MuJoCo loads models from files)."""
    text = _model_xml(block_left)
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"torchrl_tmpo_dual_target_fetch_{digest}.xml")
    if not os.path.exists(path):
        partial = f"{path}.{os.getpid()}.part"
        with open(partial, "w") as file:
            file.write(text)
        os.replace(partial, path)  # atomic: parallel workers never read half a file
    return path


@functools.lru_cache(maxsize=None)
def _compiled_model(path: str):
    """The scene compiled once per process: parsing the XML takes ~0.2 s, and a grouped env builds one
    simulator per slot. Each env gets its own copy (``mj_copyModel``: the same numbers, bit for bit)."""
    import mujoco

    return mujoco.MjModel.from_xml_path(path)


def _make_fetch_core(block_left: bool = False, start_range: float = FETCH_START_RANGE, action_repeat: int = 1,
                     episode_steps: int = 24):
    """The gymnasium env (built by ``gymnasium.make(DUAL_TARGET_FETCH_ID, ...)``)."""
    from gymnasium_robotics.envs.fetch.fetch_env import MujocoFetchEnv

    class DualTargetFetchCore(MujocoFetchEnv):
        """Fetch with a fixed nominal block start; success at either goal; ends on success."""

        def __init__(self) -> None:
            initial_qpos = {"robot0:slide0": 0.405, "robot0:slide1": 0.48, "robot0:slide2": 0.0,
                            "object0:joint": [1.25, 0.53, 0.4, 1.0, 0.0, 0.0, 0.0]}
            super().__init__(model_path=_model_path(block_left), has_object=True, block_gripper=False,
                             n_substeps=20, gripper_extra_height=0.2, target_in_the_air=False, target_offset=0.0,
                             obj_range=start_range, target_range=0.0, distance_threshold=0.05,
                             initial_qpos=initial_qpos, reward_type="sparse")

        def _initialize_simulation(self) -> None:  # MujocoRobotEnv's, with the model copied from the cache
            self.model = copy.copy(_compiled_model(self.fullpath))
            self.data = self._mujoco.MjData(self.model)
            self._model_names = self._utils.MujocoModelNames(self.model)
            self.model.vis.global_.offwidth = self.width
            self.model.vis.global_.offheight = self.height
            self._env_setup(initial_qpos=self.initial_qpos)
            self.initial_time = self.data.time
            self.initial_qpos = np.copy(self.data.qpos)
            self.initial_qvel = np.copy(self.data.qvel)

        def _reset_sim(self) -> bool:
            self._mujoco.mj_resetData(self.model, self.data)
            self.data.time = self.initial_time
            self.data.qpos[:] = np.copy(self.initial_qpos)
            self.data.qvel[:] = np.copy(self.initial_qvel)
            start = np.asarray(FETCH_BLOCK_START) + self.np_random.uniform(-self.obj_range, self.obj_range, size=2)
            object_qpos = self._utils.get_joint_qpos(self.model, self.data, "object0:joint")
            object_qpos[:2] = start
            self._utils.set_joint_qpos(self.model, self.data, "object0:joint", object_qpos)
            self._mujoco.mj_forward(self.model, self.data)
            return True

        def _sample_goal(self) -> np.ndarray:  # Fetch's single goal: unused (both goals are fixed)
            x, y = goal_positions()[TARGET_LEFT]
            return np.array([x, y, self.height_offset])

        def _is_success(self, achieved_goal, desired_goal):
            return float(target_at(np.asarray(achieved_goal), self.height_offset) != TARGET_NONE)

        def compute_terminated(self, achieved_goal, desired_goal, info) -> bool:
            return bool(info["is_success"])

        def _render_callback(self) -> None:  # no single target to draw
            pass

    return DualTargetFetchWrapper(DualTargetFetchCore(), action_repeat=action_repeat, max_episode_steps=episode_steps)


def target_at(block_position: np.ndarray, rest_height: float, threshold: float = 0.05,
              goals: dict[int, np.ndarray] | None = None) -> int:
    """The goal a block at ``block_position`` ``[3]`` rests on (:data:`TARGET_NONE` if none).

    ``goals`` maps each target to its ``(x, y)`` centre (default: this Fetch scene's
    :func:`goal_positions`; the robosuite task passes its own).
    """
    if block_position[2] > rest_height + _REST_TOLERANCE:
        return TARGET_NONE
    for target, goal in (goal_positions() if goals is None else goals).items():
        if np.linalg.norm(block_position[:2] - goal) < threshold:
            return target
    return TARGET_NONE


class DualTargetFetchWrapper(gymnasium.Wrapper):
    """Box observation (Fetch's ``"observation"``), action repeat and a step limit.

    Args:
        env: the dual-target Fetch core env.
        action_repeat: simulator steps per env step (the same action).
        max_episode_steps: env steps before the episode is truncated.
    """

    def __init__(self, env, *, action_repeat: int, max_episode_steps: int) -> None:
        if action_repeat < 1 or max_episode_steps < 1:
            raise ValueError(f"action_repeat and max_episode_steps must be >= 1, got {action_repeat}, "
                             f"{max_episode_steps}.")
        super().__init__(env)
        self.observation_space = env.observation_space["observation"]
        self.action_repeat, self.max_episode_steps, self.elapsed = action_repeat, max_episode_steps, 0

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.elapsed = 0
        return obs["observation"], {**info, "is_success": False}

    def step(self, action):
        reward = 0.0
        for _ in range(self.action_repeat):
            obs, step_reward, terminated, _, info = self.env.step(action)
            reward += step_reward
            if terminated:
                break
        self.elapsed += 1
        truncated = not terminated and self.elapsed >= self.max_episode_steps
        return obs["observation"], reward, terminated, truncated, info

    @property
    def rest_height(self) -> float:
        """The block centre's height when it rests on the table."""
        return float(self.env.unwrapped.height_offset)


def make_dual_target_fetch(block_left: bool = False, max_episode_steps: int = 24, *, action_repeat: int = 1,
                           start_range: float = FETCH_START_RANGE):
    """One dual-target Fetch gymnasium env (``reset(seed=)`` reproducible; ends on success).

    Examples:
        >>> env = make_dual_target_fetch()
        >>> obs, _ = env.reset(seed=0)
        >>> obs.shape, env.action_space.shape, bool((obs == env.reset(seed=0)[0]).all())
        ((25,), (4,), True)
        >>> env.close()
    """
    register_gymnasium_robotics()  # the Fetch core is built from gymnasium-robotics' MujocoFetchEnv
    # No gymnasium TimeLimit / order enforcing / checker: the wrapper counts steps itself.
    return gymnasium.make(DUAL_TARGET_FETCH_ID, block_left=block_left, start_range=start_range,
                          action_repeat=action_repeat, episode_steps=max_episode_steps)


def dual_target_fetch_env(num_envs: int, *, block_left: bool = False, max_episode_steps: int = 24,
                          action_repeat: int = 1, start_range: float = FETCH_START_RANGE):
    """A batch of dual-target Fetch envs (a :class:`GymnasiumGroupEnv`: seeded shared resets).

    Entries: ``"observation"`` ``[N, 25]`` float64, ``"action"`` ``[N, 4]``, ``"success"`` and the
    done flags; no reward worth reading (score episodes with ``SuccessEfficiencyReward``).
    ``start_range``: the half-width (m) of the block's start square
    (:data:`FETCH_SHIFTED_START_RANGE` for the shifted scene).

    Examples:
        >>> env = dual_target_fetch_env(2)
        >>> td = env.reset(TensorDict({"group_seed": torch.tensor([3, 3])}, [2]))
        >>> td["observation"].shape, bool((td["observation"][0] == td["observation"][1]).all())
        (torch.Size([2, 25]), True)
        >>> env.close()
    """
    from torchrl_tmpo.envs.gymnasium_group_env import GymnasiumGroupEnv

    make_env = functools.partial(make_dual_target_fetch, block_left, max_episode_steps, action_repeat=action_repeat,
                                 start_range=start_range)
    return GymnasiumGroupEnv(make_env, num_envs)


def reached_target(block_positions: torch.Tensor, success: torch.Tensor, valid: torch.Tensor, *,
                   goals: dict[int, np.ndarray] | None = None) -> torch.Tensor:
    """Which goal each successful episode placed the block on, from its recorded block positions.

    Args:
        block_positions: ``[N, L, 3]`` block position after each executed step.
        success: ``[N, L]`` the per-step success flag.
        valid: ``[N, L]`` executed steps.
        goals: the LEFT and RIGHT goals' ``(x, y)`` (default: the Fetch task's, :func:`goal_positions`).

    Returns:
        ``[N]`` int64: :data:`TARGET_LEFT` / :data:`TARGET_RIGHT` for the goal nearest to the
        block at its first successful step, :data:`TARGET_NONE` for failed episodes.

    Examples:
        >>> left = torch.tensor([*goal_positions()[TARGET_LEFT], 0.425])
        >>> positions = torch.stack([left, left]).reshape(2, 1, 3).double()
        >>> reached_target(positions, torch.tensor([[True], [False]]), torch.ones(2, 1, dtype=torch.bool)).tolist()
        [1, 0]
    """
    if block_positions.ndim != 3 or block_positions.shape[-1] != 3 or success.shape != block_positions.shape[:2] \
            or valid.shape != success.shape:
        raise ValueError(f"block_positions must be [N, L, 3], success and valid [N, L]; got "
                         f"{tuple(block_positions.shape)}, {tuple(success.shape)}, {tuple(valid.shape)}.")
    hit = success.bool() & valid.bool()
    first = hit.long().argmax(-1)
    at = block_positions[torch.arange(len(first)), first, :2].double()
    goals = goal_positions() if goals is None else goals
    distances = torch.stack([(at - torch.tensor(goals[t], dtype=torch.float64)).norm(dim=-1) for t in (TARGET_LEFT, TARGET_RIGHT)], -1)
    label = torch.where(distances[:, 0] <= distances[:, 1], TARGET_LEFT, TARGET_RIGHT)
    return torch.where(hit.any(-1), label, TARGET_NONE)


def _pick_and_place_action(obs: np.ndarray, phase: dict, goal_xy: np.ndarray, rest_height: float) -> np.ndarray:
    """One step of the scripted controller (``phase`` carries its state between steps)."""
    grip, block, fingers = obs[GRIP_POSITION], obs[BLOCK_POSITION], obs[FINGERS]
    carry_height = rest_height + 0.06

    def towards(target, gripper):  # Fetch moves the gripper by 0.05 * action: aim to arrive in one step
        return np.concatenate([np.clip((target - grip) / 0.05, -1.0, 1.0), [gripper]])

    if phase["name"] == "approach":
        above = np.array([*block[:2], block[2] + 0.05])
        if np.linalg.norm(grip[:2] - block[:2]) < 0.01 and abs(grip[2] - above[2]) < 0.02:
            phase["name"] = "descend"
        else:
            return towards(above, 1.0)
    if phase["name"] == "descend":
        if abs(grip[2] - block[2]) < 0.01 and np.linalg.norm(grip[:2] - block[:2]) < 0.01:
            phase["name"], phase["closing"] = "grasp", 0
        else:
            return towards(block, 1.0)
    if phase["name"] == "grasp":
        phase["closing"] += 1
        if phase["closing"] > 2 or fingers.sum() < 0.052:
            phase["name"] = "carry"
        else:
            return towards(block, -1.0)
    if phase["name"] == "carry":
        carry = np.array([*goal_xy, carry_height])
        if np.linalg.norm(block[:2] - goal_xy) < 0.01:
            phase["name"] = "lower"
        else:
            lift = grip[2] < carry_height - 0.02 and np.linalg.norm(block[:2] - goal_xy) > 0.05
            return towards(np.array([*grip[:2], carry_height]) if lift else carry, -1.0)
    return towards(np.array([*goal_xy, rest_height]), -1.0)  # lower: success as it touches down


def scripted_fetch_episode(env, target: int, *, seed: int, rng: np.random.Generator | None = None,
                           action_noise: float = 0.0, goal_jitter: float = 0.0) -> dict:
    """One episode of the state-based pick-and-place controller to ``target`` (LEFT or RIGHT).

    Args:
        env: a dual-target Fetch env (:func:`make_dual_target_fetch`).
        target: :data:`TARGET_LEFT` or :data:`TARGET_RIGHT`.
        seed: the reset seed.
        rng: for the noise and the jitter (needed when either is non-zero).
        action_noise: std of Gaussian noise added to every action (clipped to ``[-1, 1]``).
        goal_jitter: half-width of a uniform jitter of the placement point (per episode).

    Returns:
        ``{"observations": [T, 25] (before each step), "actions": [T, 4], "next_observations": [T, 25]
        (after each step), "step_success": [T] bool, "success": bool, "target": int (the goal
        reached, TARGET_NONE if none), "steps": T}``.

    Examples:
        >>> env = make_dual_target_fetch()
        >>> episode = scripted_fetch_episode(env, TARGET_RIGHT, seed=0)
        >>> episode["success"], episode["target"] == TARGET_RIGHT
        (True, True)
    """
    if target not in (TARGET_LEFT, TARGET_RIGHT):
        raise ValueError(f"target must be TARGET_LEFT ({TARGET_LEFT}) or TARGET_RIGHT ({TARGET_RIGHT}), got {target!r}.")
    if (action_noise or goal_jitter) and rng is None:
        raise ValueError("scripted_fetch_episode needs an rng for a non-zero action_noise or goal_jitter.")
    obs, _ = env.reset(seed=seed)
    rest_height = env.rest_height
    goal_xy = goal_positions()[target] + (rng.uniform(-goal_jitter, goal_jitter, 2) if goal_jitter else 0.0)
    phase, observations, actions, next_observations, step_success = {"name": "approach"}, [], [], [], []
    while True:
        action = _pick_and_place_action(obs, phase, goal_xy, rest_height)
        if action_noise:
            action = np.clip(action + action_noise * rng.normal(size=4), -1.0, 1.0)
        observations.append(obs)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        next_observations.append(obs)
        step_success.append(bool(info.get("is_success", False)))
        if terminated or truncated:
            break
    success = step_success[-1]
    return {"observations": np.stack(observations), "actions": np.stack(actions),
            "next_observations": np.stack(next_observations), "step_success": np.array(step_success),
            "success": success, "target": target_at(obs[BLOCK_POSITION], rest_height) if success else TARGET_NONE,
            "steps": len(actions)}


def dual_target_fetch_demonstrations(
    episodes_per_target: int, *, horizon: int, seed: int = 0, max_episode_steps: int = 24, action_repeat: int = 1,
    action_noise: float = 0.1, goal_jitter: float = 0.02,
) -> TensorDict:
    """Chunked BC data from scripted LEFT and RIGHT pick-and-place episodes (equal numbers).

    The layout of :func:`~torchrl_tmpo.tasks.wall_detour_demonstrations`: ``"x"`` ``[M, H, 4]``
    (the next H actions, zeros past the end), ``("cond", "observation")`` ``[M, 25]``,
    ``"target"`` and ``"episode"`` ``[M]`` (for checks; the BC loss reads neither); only
    successful episodes are kept.

    Examples:
        >>> data = dual_target_fetch_demonstrations(2, horizon=4)
        >>> data["x"].shape[1:], data["cond", "observation"].shape[1:], sorted(set(data["target"].tolist()))
        (torch.Size([4, 4]), torch.Size([25]), [1, 2])
    """
    env = make_dual_target_fetch(False, max_episode_steps, action_repeat=action_repeat)
    try:
        return chunked_scripted_demonstrations(
            env, scripted_fetch_episode, episodes_per_target, horizon=horizon, action_dim=4, seed=seed,
            action_noise=action_noise, goal_jitter=goal_jitter,
        )
    finally:
        env.close()


def chunked_scripted_demonstrations(
    env, scripted_episode, episodes_per_target: int, *, horizon: int, action_dim: int, seed: int,
    action_noise: float, goal_jitter: float,
) -> TensorDict:
    """Runs ``scripted_episode`` to each target (LEFT first, then RIGHT) and cuts the successful
    episodes into action chunks: the layout of :func:`dual_target_fetch_demonstrations`, for
    either simulator (``scripted_episode(env, target, seed=, rng=, action_noise=, goal_jitter=)``
    returns ``actions``, ``observations``, ``target`` and ``success``).
    """
    rng = np.random.default_rng(seed)
    chunks, observations, targets, episodes = [], [], [], []
    for episode in range(2 * episodes_per_target):
        target = TARGET_LEFT if episode < episodes_per_target else TARGET_RIGHT
        demo = scripted_episode(env, target, seed=seed * 100_003 + episode, rng=rng, action_noise=action_noise,
                                goal_jitter=goal_jitter)
        if not demo["success"]:
            continue
        actions = np.concatenate([demo["actions"], np.zeros((horizon, action_dim))])
        for t in range(len(demo["actions"])):
            chunks.append(actions[t : t + horizon])
            observations.append(demo["observations"][t])
            targets.append(demo["target"])
            episodes.append(episode)
    count = len(chunks)
    if not count:
        raise RuntimeError(
            f"no scripted demonstration succeeded ({scripted_episode.__name__}, {2 * episodes_per_target} "
            "episodes); check the controller and the step budget."
        )
    return TensorDict(
        {
            "x": torch.tensor(np.stack(chunks), dtype=torch.float32),
            "cond": TensorDict({"observation": torch.tensor(np.stack(observations), dtype=torch.float32)}, [count]),
            "target": torch.tensor(targets),
            "episode": torch.tensor(episodes),
        },
        batch_size=[count],
    )
