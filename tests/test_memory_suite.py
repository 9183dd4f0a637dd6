"""The CPU memory-task suite: experts, chance-level history-blind play, determinism, LeRobot integration."""

import gymnasium as gym
import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env

from lerobot_policy_memoryvla.memory_suite import TASKS, MemorySuiteEnv, make_memory_env
from lerobot_policy_memoryvla.memory_suite.record import record
from lerobot_policy_memoryvla.memory_suite.tasks import AGENT_START


def play(env, seed: int, blind: bool = False) -> tuple[bool, list[np.ndarray]]:
    observation, _ = env.reset(seed=seed)
    frames, done, info = [observation["pixels"]], False, {}
    while not done:
        observation, _, terminated, truncated, info = env.step(env.unwrapped.expert_action(blind=blind))
        frames.append(observation["pixels"])
        done = terminated or truncated
    return bool(info["is_success"]), frames


@pytest.mark.parametrize("task", sorted(TASKS))
def test_expert_succeeds(task):
    env = make_memory_env(task)
    successes = [play(env, seed)[0] for seed in range(100)]
    assert np.mean(successes) >= 0.95


@pytest.mark.parametrize("task", sorted(TASKS))
def test_history_blind_expert_is_at_chance(task):
    env = make_memory_env(task)
    rate = np.mean([play(env, seed, blind=True)[0] for seed in range(300)])
    chance = env.unwrapped.chance
    tolerance = 3 * np.sqrt(chance * (1 - chance) / 300) + 0.01
    assert abs(rate - chance) <= tolerance, (rate, chance)


@pytest.mark.parametrize("task", ["ShellGame", "RememberColor-5"])
def test_only_the_cue_frames_show_the_hidden_target(task):
    """Changing the hidden target changes the cue frames and nothing that is visible afterwards."""
    env = make_memory_env(task)
    env.reset(seed=0)
    layout = env.unwrapped
    other = (layout.answer + 1) % len(layout.options)

    def frame_with(answer):
        original = layout.answer
        layout.answer = answer
        frame = layout.render()
        layout.answer = original
        return frame

    assert not np.array_equal(frame_with(other), layout.render())  # the cue shows it
    for _ in range(layout.choice_start):
        env.step(layout.expert_action())
    assert np.array_equal(frame_with(other), layout.render())  # the decision frame does not


def test_pushed_buttons_look_like_unpushed_ones():
    env = make_memory_env("PushButtons", expert_noise=0.0)
    env.reset(seed=0)
    layout = env.unwrapped
    home = layout.render()
    while layout.pressed == 0:
        env.step(layout.expert_action())
    env.step(layout.expert_action())  # released, moving back home
    layout.agent = AGENT_START.copy()
    assert np.array_equal(layout.render(), home)  # with the agent home again nothing shows the progress


@pytest.mark.parametrize("task", sorted(TASKS))
def test_rendering_is_deterministic_for_a_seed(task):
    env = make_memory_env(task)
    _, a = play(env, 7)
    _, b = play(env, 7)
    _, c = play(env, 8)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert len(a) != len(c) or not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_gym_registration_and_spaces():
    env = gym.make("MemorySuite/RememberColor-9-v0", image_size=64)
    observation, info = env.reset(seed=0)
    assert observation["pixels"].shape == (64, 64, 3) and observation["pixels"].dtype == np.uint8
    assert observation["agent_pos"].shape == (8,) and info == {"is_success": False}
    assert env.action_space.shape == (7,) and env.unwrapped.num_cubes == 9
    assert env.spec.max_episode_steps == 40
    with pytest.raises(ValueError, match="Unknown memory-suite task"):
        make_memory_env("ShellGames")


def test_env_config_makes_vector_envs_with_task_descriptions():
    assert EnvConfig.get_choice_class("memory_suite") is MemorySuiteEnv
    config = MemorySuiteEnv(task="ShellGame,PushButtons", image_size=48)
    envs = make_env(config, n_envs=2)
    assert set(envs) == {"ShellGame", "PushButtons"}
    vec = envs["PushButtons"][0]
    observation, _ = vec.reset(seed=[0, 1])
    assert observation["pixels"].shape == (2, 48, 48, 3)
    descriptions = list(vec.call("task_description"))
    assert all(d.startswith("press the ") for d in descriptions) and descriptions[0] != descriptions[1]
    assert vec.call("_max_episode_steps")[0] == 100
    for task_envs in envs.values():
        task_envs[0].close()
    with pytest.raises(ValueError, match="choose from"):
        MemorySuiteEnv(task="Nope")


def test_recorder_writes_a_loadable_deterministic_dataset(tmp_path):
    a = record("ShellGame", 3, tmp_path / "a", seed=5, image_size=48, progress=False)
    b = record("ShellGame", 3, tmp_path / "b", seed=5, image_size=48, progress=False)
    assert a.meta.total_episodes == 3 and a.meta.fps == 10
    dataset = LeRobotDataset(
        a.repo_id,
        root=tmp_path / "a",
        delta_timestamps={"observation.image": [-0.8, -0.4, 0.0], "action": [0.0, 0.1, 0.2]},
    )
    sample = dataset[2]
    assert sample["observation.image"].shape == (3, 3, 48, 48)
    assert sample["observation.image_is_pad"].tolist() == [True, True, False]
    assert sample["action"].shape == (3, 7) and sample["task"] == "touch the cup that hides the ball"
    reloaded_b = LeRobotDataset(b.repo_id, root=tmp_path / "b")
    plain_a = LeRobotDataset(a.repo_id, root=tmp_path / "a")
    for i in (0, len(plain_a) - 1):
        assert np.array_equal(plain_a[i]["action"].numpy(), reloaded_b[i]["action"].numpy())
