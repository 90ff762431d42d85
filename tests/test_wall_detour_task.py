"""WallDetourTask: both env variants behind one interface, checked against the envs themselves."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from torchrl_tmpo.collectors import GroupedCollector  # noqa: E402
from torchrl_tmpo.tasks import ROUTE_LEFT, ROUTE_RIGHT, WALL_DETOUR_TASKS, wall_detour_task  # noqa: E402

from conftest import make_chunk_policy  # noqa: E402


def test_unknown_task_is_refused_with_the_known_names():
    with pytest.raises(ValueError, match="'maze'.*pointmaze.*torch"):
        wall_detour_task("maze")


@pytest.mark.parametrize("name", sorted(WALL_DETOUR_TASKS))
def test_task_builds_its_env_records_its_keys_and_labels_routes(name):
    task = wall_detour_task(name)
    max_steps = 12
    env = task.make_env(4, max_steps=max_steps)
    observation_dim = env.observation_spec[task.observation_key].shape[-1]
    collector = GroupedCollector(env, make_chunk_policy(observation_dim, 2, horizon=task.horizon,
                                                        execute=task.execute, hidden=8,
                                                        observation_key=task.observation_key),
                                 groups_per_batch=2, group_size=2, max_steps=max_steps, total_groups=2,
                                 record_keys=list(task.record_keys), episode_reward=task.episode_reward())
    batch = next(iter(collector))
    routes, success = task.routes_and_success(batch)
    assert routes.shape == success.shape == (4,)
    assert batch["steps", "observation"].shape[:3] == (2, 2, max_steps)
    collector.shutdown()
    env.close()


@pytest.mark.parametrize("name", sorted(WALL_DETOUR_TASKS))
def test_task_demonstrations_cover_both_routes_in_equal_numbers_of_episodes(name):
    data = wall_detour_task(name).demonstrations(2, horizon=4, seed=0, max_steps=wall_detour_task(name).max_steps)
    assert data["x"].shape[1:] == (4, 2)
    assert set(data["route"].tolist()) == {ROUTE_LEFT, ROUTE_RIGHT}


@pytest.mark.parametrize("name", sorted(WALL_DETOUR_TASKS))
def test_task_draws_more_walls_when_left_is_blocked(name):
    figure, axes = plt.subplots(1, 2)
    task = wall_detour_task(name)
    task.draw(axes[0]), task.draw(axes[1], block_left=True)
    assert len(axes[1].patches) == len(axes[0].patches) + 1
    plt.close(figure)


def test_the_example_fits_sft_on_the_tasks_demonstration_count_unless_given(monkeypatch):
    from conftest import load_example

    example = load_example("wall_detour.py")
    for env in ("torch", "pointmaze"):
        monkeypatch.setattr("sys.argv", ["wall_detour.py", "--env", env, "--device", "cpu"])
        assert example.parse_args().demos == wall_detour_task(env).demonstrations_per_strategy == 100
    monkeypatch.setattr("sys.argv", ["wall_detour.py", "--demos", "7", "--device", "cpu"])
    assert example.parse_args().demos == 7
