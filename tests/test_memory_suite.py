"""The CPU memory-task suite: experts, chance-level history-blind play, determinism, LeRobot integration."""

import os

import gymnasium as gym
import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.envs.configs import EnvConfig
from lerobot.envs.factory import make_env

from lerobot_policy_memoryvla.envs import MemorySuiteEnv, record
from lerobot_policy_memoryvla.envs.memory_suite import TASKS, make_memory_env
from lerobot_policy_memoryvla.envs.memory_suite.tasks import SuiteSettings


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


CHOICE_TASKS = [t for t in sorted(TASKS) if t != "PushButtons"]


def run_until_choice(env, seed: int, answer: int):
    """Observations (pixels, state) and expert actions up to the first choice frame, answer fixed."""
    observation, _ = env.reset(seed=seed, options={"answer": answer})
    task = env.unwrapped
    pixels, states, actions = [observation["pixels"]], [observation["agent_pos"]], []
    while task.step_count < task.choice_start:
        actions.append(task.expert_action())
        observation, *_ = env.step(actions[-1])
        pixels.append(observation["pixels"])
        states.append(observation["agent_pos"])
    return pixels, states, actions


@pytest.mark.parametrize("task", CHOICE_TASKS)
def test_nothing_but_the_cue_shows_the_answer(task):
    """Episodes that differ only in the hidden answer: the cue frames differ; every later frame up to and
    including the first choice frame, every state and every expert action are identical."""
    env = make_memory_env(task)
    for seed in range(5):
        env.reset(seed=seed)
        runs = [run_until_choice(env, seed, a) for a in range(len(env.unwrapped.options))]
        cue = env.unwrapped.cue_steps
        pixels, states, actions = runs[0]
        for other_pixels, other_states, other_actions in runs[1:]:
            assert not np.array_equal(other_pixels[0], pixels[0])  # the cue does show it
            for k in range(cue, len(pixels)):
                assert np.array_equal(other_pixels[k], pixels[k]), f"frame {k} differs"
            assert np.array_equal(np.stack(other_states), np.stack(states))
            assert np.array_equal(np.stack(other_actions), np.stack(actions))


@pytest.mark.parametrize("task", CHOICE_TASKS)
def test_actions_before_the_choice_are_ignored(task):
    """The body cannot carry the answer: whatever a policy does during cue and delay, it stays home."""
    env = make_memory_env(task)
    observation, _ = env.reset(seed=0)
    start = observation["agent_pos"].copy()
    push = np.array([1, 1, 0, 0, 0, 0, 1], dtype=np.float32)
    for _ in range(env.unwrapped.choice_start):
        observation, _, terminated, _, _ = env.step(push)
        assert not terminated
    assert np.array_equal(observation["agent_pos"], start)
    observation, *_ = env.step(push)  # the choice phase: now it moves
    assert not np.array_equal(observation["agent_pos"], start)


def test_pushbuttons_progress_is_invisible_after_each_press():
    """After every press the agent is home, open and held for hold_steps: the frames, states and expert
    actions of those no-op phases equal the episode's first frame, whatever the progress."""
    env = make_memory_env("PushButtons")
    for seed in range(3):
        observation, _ = env.reset(seed=seed)
        task = env.unwrapped
        first = observation
        holds = 0
        while not task.success:
            pressed = task.pressed
            observation, _, terminated, truncated, _ = env.step(task.expert_action())
            assert not truncated
            if task.pressed > pressed and not task.success:
                holds += 1
                for _ in range(task.hold_steps):
                    assert np.array_equal(observation["pixels"], first["pixels"])
                    assert np.array_equal(observation["agent_pos"], first["agent_pos"])
                    action = task.expert_action()
                    assert not action.any()  # the expert's no-op: identical whatever the progress
                    observation, *_ = env.step(np.ones(7, dtype=np.float32))  # ignored
        assert holds == task.num_buttons - 1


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
    assert env.spec.max_episode_steps == 4 + 4 + 32
    assert make_memory_env("ShellGame", delay_steps=24).spec.max_episode_steps == 4 + 24 + 32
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
    policy = os.sched_getscheduler(0)
    a, _ = record(MemorySuiteEnv(task="ShellGame", image_size=48), 3, tmp_path / "a", seed=5, progress=False)
    b, _ = record(MemorySuiteEnv(task="ShellGame", image_size=48), 3, tmp_path / "b", seed=5, progress=False)
    assert a.meta.total_episodes == 3 and a.meta.fps == 10
    # the AV1 encoder makes the thread real-time where it may (as root); a later lerobot-train would inherit it
    assert os.sched_getscheduler(0) == policy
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


def test_the_recorder_s_noise_injection_moves_the_env_and_keeps_the_expert_s_labels(tmp_path):
    """action_noise (DART): the env executes a perturbed action, the dataset keeps the expert's; seeded."""
    env = MemorySuiteEnv(task="ShellGame", image_size=48)
    clean, _ = record(env, 1, tmp_path / "clean", seed=5, progress=False)
    noisy, _ = record(env, 1, tmp_path / "noisy", seed=5, progress=False, action_noise=0.5)
    again, _ = record(env, 1, tmp_path / "again", seed=5, progress=False, action_noise=0.5)

    def column(dataset, root, key):
        frames = LeRobotDataset(dataset.repo_id, root=root)
        return np.stack([frames[i][key].numpy() for i in range(len(frames))])

    clean_state = column(clean, tmp_path / "clean", "observation.state")
    noisy_state = column(noisy, tmp_path / "noisy", "observation.state")
    noisy_action = column(noisy, tmp_path / "noisy", "action")
    assert np.array_equal(noisy_state, column(again, tmp_path / "again", "observation.state"))
    steps = min(len(clean_state), len(noisy_state))
    assert not np.allclose(clean_state[:steps], noisy_state[:steps])  # the noise moved the agent
    # the labels are the expert's: the frozen cue phase records exact zeros, where noise would show
    frozen = (noisy_action == 0).all(axis=1)
    assert frozen[0] and np.abs(noisy_action).max() <= 1.0
    with pytest.raises(ValueError, match="action_noise"):
        record(env, 1, tmp_path / "bad", progress=False, action_noise=-0.1)


def test_the_recorder_stores_each_episode_s_own_instruction(tmp_path):
    """PushButtons draws its instruction (which buttons, in which order) at every reset."""
    env = MemorySuiteEnv(task="PushButtons", image_size=48)
    dataset, tried = record(env, 3, tmp_path / "data", progress=False)
    sim = env.make_env("PushButtons")
    expected = [(sim.reset(seed=s), sim.unwrapped.task_description())[1] for s in range(tried)]
    recorded = LeRobotDataset(dataset.repo_id, root=tmp_path / "data")
    starts = recorded.meta.episodes["dataset_from_index"]
    assert tried == 3  # the expert succeeded on seeds 0-2, so episode k is seed k
    assert [recorded[int(i)]["task"] for i in starts] == expected
    assert len(set(expected)) > 1


def test_wilson_interval_and_the_chunk_leak_check():
    from benchmarks.study import wilson_interval
    from lerobot_policy_memoryvla.envs.memory_suite import check_no_chunk_leak

    low, high = wilson_interval(50, 100)
    assert abs(low - 40.4) < 0.1 and abs(high - 59.6) < 0.1  # the textbook 95% interval of 50/100
    low, high = wilson_interval(100, 100)
    assert abs(high - 100.0) < 1e-9 and 96.0 < low < 96.5  # never a zero-width interval at 100%
    for n in (7, 100, 300, 1000):  # the bounds hold the rate itself, also at 0% and 100% (plot error bars)
        assert wilson_interval(n, n)[1] == 100.0 and wilson_interval(0, n)[0] == 0.0
    check_no_chunk_leak(SuiteSettings(), chunk_size=8, ensemble_horizon=5)  # the defaults: cue 4, delay 4
    with pytest.raises(ValueError, match="n_action_steps=8 the chunk planned at step 0"):
        check_no_chunk_leak(SuiteSettings(delay_steps=3), chunk_size=8)
    with pytest.raises(ValueError, match="ensemble averages chunks of the last 7 steps"):
        check_no_chunk_leak(SuiteSettings(), chunk_size=8, ensemble_horizon=7)
