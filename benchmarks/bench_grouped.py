"""Env steps per second of GroupedCollector vs TorchRL's stock Collector vs a raw gymnasium loop.

Same env, same number of sub-envs (G x K), same chunk policy (an ActionChunkPolicy queried
every H' steps), measured side by side in one run:

* ``grouped``: ``GroupedCollector`` on a ``SerialEnv`` (shared resets, partial steps);
* ``stock``: TorchRL's ``Collector`` on the same ``SerialEnv`` wrapped in ``MultiAction``;
* ``raw``: a Python loop over ``gymnasium`` envs calling the same policy every H' steps.

    python benchmarks/bench_grouped.py [--rounds 3] [--out results.json]

Targets: grouped >= 1.0x stock; grouped >= 0.85x raw on the simulator-bound env. Prints JSON.
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv
from torchrl.envs.transforms import MultiAction

from torchrl_tmpo.collectors import GroupedCollector
from torchrl_tmpo.envs import HAS_GYMNASIUM_ROBOTICS
from torchrl_tmpo.modules import ActionChunkPolicy, ChunkVelocity, FlowSampler, FlowSDE
from timing import emit, median_times  # benchmarks/timing.py

GROUPS, SLOTS, HORIZON, EXECUTE, MAX_STEPS = 2, 4, 4, 4, 40
ENVS = {"pointmaze": ("PointMaze_UMaze-v3", "observation"), "fetch_reach": ("FetchReach-v4", "observation")}


def make_policy(observation_dim: int, action_dim: int) -> ActionChunkPolicy:
    torch.manual_seed(0)
    net = ChunkVelocity(HORIZON, action_dim, observation_dim, hidden=32, num_blocks=1)
    sampler = FlowSampler(net, FlowSDE(0.5), event_shape=(HORIZON, action_dim), num_steps=2)
    return ActionChunkPolicy(sampler, execute_horizon=EXECUTE)


def grouped_runner(env_id: str, policy):
    """One batch of GroupedCollector per call (env and collector built once)."""
    env = SerialEnv(GROUPS * SLOTS, lambda: GymEnv(env_id))
    collector = GroupedCollector(env, policy, num_groups=GROUPS, group_size=SLOTS, max_steps=MAX_STEPS)
    batches = iter(collector)
    return (lambda: int(next(batches)["trajectories", "env_steps"].sum())), collector.shutdown


def stock_runner(env_id: str, policy):
    """One batch of TorchRL's Collector (with MultiAction) per call."""
    env = TransformedEnv(SerialEnv(GROUPS * SLOTS, lambda: GymEnv(env_id)), MultiAction())
    queries = MAX_STEPS // EXECUTE
    collector = Collector(env, policy, frames_per_batch=GROUPS * SLOTS * queries, total_frames=-1)
    batches = iter(collector)
    return (lambda: next(batches).numel() * EXECUTE), collector.shutdown


def raw_runner(env_id: str, observation_key: str, policy):
    """A Python loop over gymnasium envs (built once), the same policy every H' steps."""
    envs = [gymnasium.make(env_id) for _ in range(GROUPS * SLOTS)]

    def run() -> int:
        observations = [env.reset(seed=i // SLOTS)[0][observation_key] for i, env in enumerate(envs)]
        steps = 0
        for _ in range(MAX_STEPS // EXECUTE):
            obs = torch.as_tensor(np.stack(observations), dtype=torch.float32)
            with torch.no_grad():
                chunk = policy(TensorDict({"observation": obs}, [len(envs)]))["action"].numpy()
            for i, env in enumerate(envs):
                for j in range(EXECUTE):
                    observation, *_ = env.step(chunk[i, j])
                    steps += 1
                observations[i] = observation[observation_key]
        return steps

    return run, lambda: [env.close() for env in envs]


def bench_env(env_id: str, observation_key: str, rounds: int) -> dict:
    probe = gymnasium.make(env_id)
    observation_dim = probe.observation_space[observation_key].shape[0]
    action_dim = probe.action_space.shape[0]
    probe.close()
    policy = make_policy(observation_dim, action_dim)
    runners = {"grouped": grouped_runner(env_id, policy), "stock": stock_runner(env_id, policy),
               "raw": raw_runner(env_id, observation_key, policy)}
    steps = {name: run() for name, (run, _) in runners.items()}
    seconds = median_times({name: run for name, (run, _) in runners.items()}, rounds)
    for _, close in runners.values():
        close()
    rate = {name: steps[name] / seconds[name] for name in steps}
    return {"env_steps": steps, "median_seconds": seconds, "env_steps_per_second": rate,
            "grouped_over_stock": rate["grouped"] / rate["stock"], "grouped_over_raw": rate["grouped"] / rate["raw"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=str, default=None)
    args = parser.parse_args()
    if not HAS_GYMNASIUM_ROBOTICS:
        raise SystemExit("bench_grouped needs gymnasium-robotics (pip install 'torchrl-tmpo[robotics]').")
    report = {"settings": {"groups": GROUPS, "slots_per_group": SLOTS, "horizon": HORIZON, "execute": EXECUTE,
                           "max_steps": MAX_STEPS, "note": "envs are built once; each timed call collects one batch"},
              "targets": {"grouped_over_stock": ">= 1.0", "grouped_over_raw (simulator-bound)": ">= 0.85"}}
    for name, (env_id, observation_key) in ENVS.items():
        report[name] = bench_env(env_id, observation_key, args.rounds)
    emit(report, args.out)


if __name__ == "__main__":
    main()
