"""WallDetour: a 2-D point agent reaches a target by a short LEFT or a longer RIGHT detour.

The paper's strategy-coverage experiment as a fast, pure-torch, batched TorchRL env. The
arena is ``[-1, 1]^2``; the agent starts near ``(0, -0.8)`` and must reach ``(0, 0.8)``.
An asymmetric wall lies across the middle (``|y| <= 0.05``, ``x`` in ``[-0.3, 0.7]``):
going around its left end is shorter (~1.9) than around its right end (~2.4). With
``block_left=True`` a second wall closes the gap between the left end and the arena's
border, the zero-adaptation evaluation where only RIGHT still reaches the target.

Reward: paid once, at the step that reaches the target (distance < ``success_radius``),
``0.9 + 0.1 * path_efficiency`` with ``path_efficiency = |target - start| /
max(path_length, |target - start|)`` (the straight-line distance over the distance actually
travelled); a trajectory that runs out of its ``max_steps`` budget gets 0. So both routes
succeed and LEFT earns slightly more (about 0.986 vs 0.967 for the scripted routes).

The route label (``"route"``: 0 none yet, 1 LEFT, 2 RIGHT, set when the agent first passes
the wall's row beside it) is an output for evaluation only: no policy input and no reward
reads it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["WallDetourEnv", "ROUTE_NONE", "ROUTE_LEFT", "ROUTE_RIGHT"]

ROUTE_NONE, ROUTE_LEFT, ROUTE_RIGHT = 0, 1, 2

START, TARGET = (0.0, -0.8), (0.0, 0.8)
WALL = (-0.3, 0.7, -0.05, 0.05)  # x_min, x_max, y_min, y_max
LEFT_BLOCK = (-1.0, -0.3, -0.05, 0.05)
_SUBSTEPS = 8  # collision checks per move: a 0.1 move is checked every 0.0125 < the wall's thickness


class WallDetourEnv(EnvBase):
    """Batched WallDetour (see the module docstring), batch ``[N]``.

    Shared resets: reset with a ``"group_seed"`` entry ``[N]`` (int64): slots with the same
    seed start at the same jittered start; the GroupedCollector does this for its groups.
    Without it, the starts come from the env's generator (``set_seed``).

    Entries: ``"observation"`` the position ``[N, 2]``; after a step also ``"success"``
    (bool ``[N, 1]``), ``"path_length"`` ``[N, 1]``, ``"route"`` (int64 ``[N, 1]``,
    evaluation only), ``"reward"``, ``"done"``, ``"terminated"``, ``"truncated"``. Actions
    ``[N, 2]`` in ``[-1, 1]`` move the agent by ``step_size * action``; a move that would
    enter a wall stops at the last free point. Partial steps (``"_step"``) are supported.

    Args:
        num_envs: N.

    Keyword Args:
        block_left: close the LEFT route (evaluation).
        max_steps: steps before truncation.
        step_size: the distance of a full-speed action.
        success_radius: distance to the target that counts as reached.
        start_jitter: half-width of the uniform jitter of the start per reset seed.
        device: torch device.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = WallDetourEnv(4)
        >>> check_env_specs(env)
        >>> td = env.reset(TensorDict({"group_seed": torch.tensor([0, 0, 1, 1])}, [4]))
        >>> bool((td["observation"][0] == td["observation"][1]).all()), bool((td["observation"][1] != td["observation"][2]).any())
        (True, True)
        >>> td = env.rand_step(td)
        >>> td["next", "route"].shape, td["next", "success"].dtype
        (torch.Size([4, 1]), torch.bool)
    """

    group_seed_key = "group_seed"
    observation_key = "observation"
    success_key = "success"
    route_key = "route"
    path_length_key = "path_length"

    def __init__(
        self,
        num_envs: int,
        *,
        block_left: bool = False,
        max_steps: int = 40,
        step_size: float = 0.1,
        success_radius: float = 0.1,
        start_jitter: float = 0.05,
        device: str | torch.device = "cpu",
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
        if max_steps < 1 or step_size <= 0 or success_radius <= 0 or start_jitter < 0:
            raise ValueError(
                f"need max_steps >= 1, step_size > 0, success_radius > 0, start_jitter >= 0; got {max_steps}, "
                f"{step_size}, {success_radius}, {start_jitter}."
            )
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.block_left, self.max_steps = block_left, max_steps
        self.step_size, self.success_radius, self.start_jitter = step_size, success_radius, start_jitter
        walls = [WALL] + ([LEFT_BLOCK] if block_left else [])
        self.walls = torch.tensor(walls, device=self.device)
        self.target = torch.tensor(TARGET, device=self.device)
        self._generator = torch.Generator().manual_seed(0)
        n, dev = num_envs, self.device
        self.position = torch.zeros(n, 2, device=dev)
        self.start = torch.zeros(n, 2, device=dev)
        self.path_length = torch.zeros(n, device=dev)
        self.step_count = torch.zeros(n, dtype=torch.long, device=dev)
        self.route = torch.zeros(n, dtype=torch.long, device=dev)
        self.seeds = torch.zeros(n, dtype=torch.long, device=dev)
        self.terminated = torch.zeros(n, dtype=torch.bool, device=dev)
        self.truncated = torch.zeros(n, dtype=torch.bool, device=dev)
        self._make_specs()

    def _make_specs(self) -> None:
        n, dev = self.batch_size[0], self.device
        self.observation_spec = Composite(
            {
                self.observation_key: Bounded(-1.0, 1.0, shape=(n, 2), device=dev),
                self.success_key: Unbounded(shape=(n, 1), dtype=torch.bool, device=dev),
                self.path_length_key: Unbounded(shape=(n, 1), device=dev),
                self.route_key: Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
            },
            shape=(n,),
            device=dev,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, 2), device=dev)
        self.reward_spec = Unbounded(shape=(n, 1), device=dev)
        # Declared as state so that the seed entry reaches _reset through TorchRL transforms too.
        self.state_spec = Composite(
            {self.group_seed_key: Unbounded(shape=(n,), dtype=torch.int64, device=dev)}, shape=(n,), device=dev
        )
        flag = {"dtype": torch.bool, "shape": (n, 1), "device": dev}
        self.done_spec = Composite(
            {key: Categorical(2, **flag) for key in ("done", "terminated", "truncated")}, shape=(n,), device=dev
        )

    @property
    def finished(self) -> torch.Tensor:
        """``[N]`` slots whose episode ended (reached the target or ran out of steps)."""
        return self.terminated | self.truncated

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))

    # --- geometry -------------------------------------------------------------------------
    def inside_wall(self, points: torch.Tensor) -> torch.Tensor:
        """Whether points ``[..., 2]`` lie inside (or on) a wall."""
        x, y = points[..., :1], points[..., 1:]
        walls = self.walls
        inside = (x >= walls[:, 0]) & (x <= walls[:, 1]) & (y >= walls[:, 2]) & (y <= walls[:, 3])
        return inside.any(-1)

    def _move(self, position: torch.Tensor, move: torch.Tensor) -> torch.Tensor:
        # Walk the move in substeps; stop at the last point before a wall or the border.
        fractions = torch.arange(1, _SUBSTEPS + 1, device=self.device) / _SUBSTEPS
        points = position.unsqueeze(1) + fractions.view(1, -1, 1) * move.unsqueeze(1)  # [n, S, 2]
        blocked = self.inside_wall(points) | (points.abs() > 1.0).any(-1)
        free = (~blocked).long().cumprod(-1)  # substeps before the first blocked one
        reached = free.sum(-1)
        stop = torch.where(reached > 0, fractions[(reached - 1).clamp_min(0)], torch.zeros_like(reached, dtype=move.dtype))
        return position + stop.unsqueeze(-1) * move

    def _route_of(self, before: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
        crossed = (before[:, 1] < 0) & (after[:, 1] >= 0)
        x = 0.5 * (before[:, 0] + after[:, 0])
        label = torch.where(x < WALL[0], ROUTE_LEFT, torch.where(x > WALL[1], ROUTE_RIGHT, ROUTE_NONE))
        return torch.where(crossed & (self.route == ROUTE_NONE), label, self.route)

    # --- TorchRL env API ------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.batch_size[0]
        reset = torch.ones(n, dtype=torch.bool, device=self.device)
        seeds = None
        if tensordict is not None:
            if "_reset" in tensordict.keys():
                reset = tensordict.get("_reset").reshape(n)
            if self.group_seed_key in tensordict.keys():
                seeds = tensordict.get(self.group_seed_key).reshape(n)
        if seeds is None:
            jitter = torch.rand(n, 2, generator=self._generator)
        else:
            # One generator per distinct seed: equal seeds, bitwise-equal starts.
            jitter = torch.stack([torch.rand(2, generator=torch.Generator().manual_seed(int(s))) for s in seeds.tolist()])
        start = torch.tensor(START, device=self.device) + self.start_jitter * (2 * jitter.to(self.device) - 1)
        if seeds is not None:
            self.seeds = torch.where(reset, seeds, self.seeds)
        self.start = torch.where(reset.unsqueeze(-1), start, self.start)
        self.position = torch.where(reset.unsqueeze(-1), start, self.position)
        self.path_length = torch.where(reset, 0.0, self.path_length)
        self.step_count = torch.where(reset, 0, self.step_count)
        self.route = torch.where(reset, ROUTE_NONE, self.route)
        self.terminated = torch.where(reset, False, self.terminated)
        self.truncated = torch.where(reset, False, self.truncated)
        out = self._observation(self.terminated.unsqueeze(-1), self.truncated.unsqueeze(-1))
        return out.set(self.group_seed_key, self.seeds.clone())

    def _observation(self, terminated: torch.Tensor, truncated: torch.Tensor) -> TensorDict:
        success = (self.position - self.target).norm(dim=-1, keepdim=True) < self.success_radius
        return TensorDict(
            {
                self.observation_key: self.position.clone(),
                self.success_key: success,
                self.path_length_key: self.path_length.unsqueeze(-1).clone(),
                self.route_key: self.route.unsqueeze(-1).clone(),
                "terminated": terminated,
                "truncated": truncated,
                "done": terminated | truncated,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.batch_size[0]
        action = tensordict.get("action")
        if action.shape[-1] != 2 or action.numel() != 2 * n:
            raise ValueError(f"WallDetourEnv expects 'action' of shape [{n}, 2], got {tuple(action.shape)}.")
        stepping = ~self.finished
        if "_step" in tensordict.keys():
            stepping = stepping & tensordict.get("_step").reshape(n)
        move = self.step_size * action.reshape(n, 2).to(self.position.dtype).clamp(-1.0, 1.0)
        before = self.position
        after = torch.where(stepping.unsqueeze(-1), self._move(before, move), before)
        self.path_length = self.path_length + (after - before).norm(dim=-1)
        self.route = torch.where(stepping, self._route_of(before, after), self.route)
        self.position = after
        self.step_count = self.step_count + stepping.long()
        reached = stepping & ((after - self.target).norm(dim=-1) < self.success_radius)
        straight = (self.target - self.start).norm(dim=-1)
        efficiency = straight / torch.maximum(self.path_length, straight)
        reward = torch.where(reached, 0.9 + 0.1 * efficiency, 0.0)
        # A finished slot keeps reporting how it ended until it is reset; a waiting one, not done.
        self.terminated = self.terminated | reached
        self.truncated = self.truncated | (stepping & ~reached & (self.step_count >= self.max_steps))
        out = self._observation(self.terminated.unsqueeze(-1), self.truncated.unsqueeze(-1))
        out.set("reward", reward.unsqueeze(-1))
        return out
