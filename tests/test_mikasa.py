"""Mikasa-Robo 1.0.0 on the CPU (set up by `make mikasa`, which `make test` runs first, with ManiSkill's YCB
mug): the suite's tasks and official protocol, the LeRobot wrapper (observations, no-op phase, success, the
failure breakdown), the scripted experts and their recorder, the env config, and end to end on
ShellGameTouch-VLA-v0: record -> lerobot-train -> lerobot-eval --env.type=mikasa."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.envs.factory import make_env_config
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_policy_memoryvla.envs import MikasaEnv, record
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.envs.mikasa.experts import touch_scene
from lerobot_policy_memoryvla.envs.mikasa.suite import (
    LEGACY_TASKS,
    PAPER_TASKS,
    load_suite,
    official_env,
    simulator,
    task_ids,
)

TASK = "ShellGameTouch-VLA-v0"
TOP = "observation.images.top"
SEED = 4242424242  # the benchmark's first evaluation seed


@pytest.fixture(scope="module")
def env():
    env = make_mikasa_env(TASK)
    yield env
    env.close()


def test_every_vla_task_of_the_release_and_the_older_ids_of_the_papers_five_are_offered():
    configs = load_suite()
    ids = task_ids()
    vla = [task for task in ids if task.endswith("-VLA-v0")]
    assert len(vla) == 97 and len(configs) == 90 and ids == vla + list(LEGACY_TASKS)
    assert vla[: len(configs)] == list(configs)  # the official stack's tasks first, in its order
    assert set(PAPER_TASKS) <= set(configs) and all(task in gym.registry for task in ids)
    # the official no-op phase: the short shell-game and colour tasks have it, Intercept does not
    assert configs[TASK].curriculum_wrapper is not None
    assert configs["RememberColor9-VLA-v0"].curriculum_wrapper is not None
    assert configs["InterceptMedium-VLA-v0"].curriculum_wrapper is None


def test_the_observation_is_the_official_one_under_lerobot_names():
    official = official_env(TASK)
    ours = make_mikasa_env(TASK, wrist_camera=True)
    try:
        raw, _ = official.reset(seed=SEED)
        observation, info = ours.reset(seed=SEED)
        rgb = raw["rgb"][0].numpy()
        assert np.array_equal(observation["pixels"]["top"], rgb[..., :3])
        assert np.array_equal(observation["pixels"]["wrist"], rgb[..., 3:])
        assert np.array_equal(observation["agent_pos"], raw["proprio"][0].numpy())
        assert ours.observation_space.contains(observation) and info == {"is_success": False}
        assert ours.task_description() == official.unwrapped.LANGUAGE_INSTRUCTION
        assert ours.task_description().startswith("Observe which cup hides the ball")
        assert ours.get_wrapper_attr("_max_episode_steps") == 30
        assert np.array_equal(ours.render(), observation["pixels"]["top"])  # lerobot-eval's video frames
    finally:
        official.close()
        ours.close()


def test_one_scene_for_all_episodes_draws_the_episodes_of_the_official_rebuilt_scene(env):
    """official_env keeps one scene (reconfiguration_freq=0); the benchmark's single env rebuilds it at every
    reset. Same seed, same episode: where the ball is, how long it shows, where the mugs land, the arm."""

    def episode(sim_env, seed):
        sim_env.reset(seed=seed)
        sim_env.step(torch.zeros(7))
        sim = sim_env.unwrapped
        mugs = torch.stack([m.pose.p[0] for m in (sim.mug_left, sim.mug_center, sim.mug_right)])
        return (
            int(sim.cup_with_ball_number[0]),
            int(sim.cue_steps_per_env[0]),
            mugs,
            sim.agent.robot.get_qpos()[0],
        )

    rebuilt = simulator(TASK, reconfiguration_freq=None)  # the task's own choice
    try:
        assert rebuilt.unwrapped.reconfiguration_freq == 1  # the official default for one env
        for seed in (SEED, SEED + 1, 7_000_000):
            a, b = episode(rebuilt, seed), episode(env.env, seed)
            assert a[:2] == b[:2], seed
            assert torch.allclose(a[2], b[2], atol=1e-4) and torch.allclose(a[3], b[3], atol=1e-4), seed
    finally:
        rebuilt.close()


def test_actions_do_nothing_while_the_ball_shows_and_act_after(env):
    env.reset(seed=SEED + 3)
    scene = touch_scene(env.env)
    start = scene.tcp.copy()
    push = np.array([1, 0, 0, 0, 0, 0, 0], dtype=np.float32)
    for _ in range(scene.acts_from):
        env.step(push)
    assert np.allclose(touch_scene(env.env).tcp, start, atol=5e-3)
    for _ in range(3):
        env.step(push)
    assert touch_scene(env.env).tcp[0] - start[0] > 0.05


def test_the_ball_shows_in_the_cue_frame_and_is_hidden_after():
    env = make_mikasa_env(TASK)
    try:
        observation, _ = env.reset(seed=SEED)
        cue = observation["pixels"]["top"].astype(int)
        red = (cue[..., 0] > 150) & (cue[..., 1] < 60) & (cue[..., 2] < 60)
        assert red.sum() >= 4  # the ball, a few pixels at 128 px
        for _ in range(touch_scene(env.env).acts_from):
            observation, *_ = env.step(np.zeros(7, dtype=np.float32))
        after = observation["pixels"]["top"].astype(int)
        assert not ((after[..., 0] > 150) & (after[..., 1] < 60) & (after[..., 2] < 60))[red].any()
    finally:
        env.close()


def test_the_expert_succeeds_and_the_episode_ends_there(env, tmp_path):
    env.outcome_log = str(tmp_path / "outcomes.jsonl")
    try:
        for seed in (SEED, SEED + 1):
            env.reset(seed=seed)
            for _ in range(30):
                _, _, terminated, truncated, info = env.step(env.expert_action())
                if terminated or truncated:
                    break
            assert terminated and info["is_success"], seed
    finally:
        env.outcome_log = None
    lines = [json.loads(line) for line in (tmp_path / "outcomes.jsonl").read_text().splitlines()]
    assert [(line["seed"], line["outcome"]) for line in lines] == [(SEED, "success"), (SEED + 1, "success")]
    assert all(1 <= line["acts_from"] <= 5 for line in lines)  # actions act once the 1-5 step cue is over


def test_without_ending_at_success_the_episode_runs_to_the_step_limit_and_stays_a_success():
    env = make_mikasa_env(TASK, end_on_success=False)
    try:
        env.reset(seed=SEED)
        successes = []
        for _ in range(30):
            _, _, terminated, truncated, info = env.step(env.expert_action())
            successes.append(info["is_success"])
            assert not terminated
        assert truncated and all(successes[-5:]) and not successes[0]  # still a success at the end
    finally:
        env.close()


def test_touching_another_mug_is_a_wrong_target_failure(env):
    env.reset(seed=SEED + 2)
    other = (touch_scene(env.env).right + 1) % 3
    for _ in range(30):  # the expert's controller, aimed at a wrong mug
        _, _, terminated, truncated, info = env.step(env.expert_action(candidate=other))
        if terminated or truncated:
            break
    assert truncated and not terminated and not info["is_success"]
    assert env.outcome(False) == "wrong target"


def test_the_colour_expert_succeeds_on_the_release_scene():
    env = make_mikasa_env("RememberColor5-VLA-v0")
    try:
        env.reset(seed=SEED)
        for _ in range(25):
            _, _, terminated, truncated, info = env.step(env.expert_action())
            if terminated or truncated:
                break
        assert info["is_success"]
    finally:
        env.close()


def test_the_intercept_expert_pushes_the_rolling_ball_into_the_goal():
    env = make_mikasa_env("InterceptMedium-VLA-v0")
    try:
        env.reset(seed=SEED)
        sim = env.env.unwrapped
        start = sim.ball.pose.p[0].numpy().copy()
        for _ in range(60):
            _, _, terminated, truncated, info = env.step(env.expert_action())
            if terminated or truncated:
                break
        # the ball left its straight path (+y, x nearly fixed) towards the goal, 0.2 m to its +x side
        assert info["is_success"] and sim.ball.pose.p[0, 0].item() - start[0] > 0.1
        assert env.outcome(True) == "success"
    finally:
        env.close()


def test_the_recorder_writes_the_official_conversion_keys_and_counts_the_tries(tmp_path):
    dataset, tried = record(MikasaEnv(task=TASK), 2, tmp_path / "data", repo_id="local/sgt", progress=False)
    assert dataset.meta.total_episodes == 2 and tried == 2  # the expert does not fail on seeds 0 and 1
    assert {TOP, OBS_STATE, ACTION} <= set(dataset.meta.features)
    assert dataset.meta.fps == 20
    frame = dataset[0]
    assert frame[TOP].shape == (3, 128, 128) and frame[ACTION].shape == (7,)
    assert frame["task"].startswith("Observe which cup hides the ball")
    assert torch.count_nonzero(frame[ACTION]) == 0  # the first frame is the cue: the expert stands still


def test_env_config_features_and_clear_errors(monkeypatch, tmp_path):
    config = make_env_config("mikasa", task=TASK, wrist_camera=True)
    assert isinstance(config, MikasaEnv)
    assert config.features_map == {
        ACTION: ACTION,
        "agent_pos": OBS_STATE,
        "pixels/top": TOP,
        "pixels/wrist": "observation.images.wrist",
    }
    assert config.features["pixels/top"].shape == (128, 128, 3) and config.features[ACTION].shape == (7,)
    with pytest.raises(ValueError, match="env.task is empty"):
        MikasaEnv(task=" ")
    with pytest.raises(ValueError, match="ShellGameTouch-v2"):
        make_mikasa_env("ShellGameTouch-v2")
    import mani_skill

    monkeypatch.setattr(mani_skill, "ASSET_DIR", tmp_path)  # a machine without the mug
    with pytest.raises(FileNotFoundError, match="025_mug/textured.obj.*YCB_DIR"):
        make_mikasa_env(TASK)


def test_the_older_ids_run_with_their_own_step_limits():
    env = make_mikasa_env("ShellGameTouch-v0")
    try:
        observation, _ = env.reset(seed=SEED)
        assert observation["pixels"]["top"].shape == (128, 128, 3) and observation["agent_pos"].shape == (7,)
        assert env.get_wrapper_attr("_max_episode_steps") == 90
        assert env.task_description() == make_mikasa_env(TASK).task_description()
    finally:
        env.close()


def test_create_envs_gives_a_vector_env_with_the_wrist_camera_when_asked():
    envs = MikasaEnv(task="RememberColor3-VLA-v0", wrist_camera=True).create_envs(n_envs=2)
    vec = envs["RememberColor3-VLA-v0"][0]
    try:
        observation, _ = vec.reset(seed=[10, 11])
        assert observation["pixels"]["top"].shape == (2, 128, 128, 3)
        assert observation["pixels"]["wrist"].shape == (2, 128, 128, 3)
        assert vec.call("_max_episode_steps") == (25, 25)
        assert list(vec.call("task_description"))[0].startswith("Observe the cube's color")
    finally:
        vec.close()


def test_told_the_answer_the_instruction_names_the_mug_over_the_ball_and_only_shell_game_touch_has_one():
    from lerobot_policy_memoryvla.envs.mikasa.env_config import MUG_SLOTS

    env = make_mikasa_env(TASK, told_answer=True)
    try:
        for seed in (SEED, SEED + 1, SEED + 2):
            env.reset(seed=seed)
            assert env.task_description() == f"Touch the {MUG_SLOTS[touch_scene(env).right]} cup."
    finally:
        env.close()
    with pytest.raises(ValueError, match="ShellGameTouch only, not 'RememberColor3-VLA-v0'"):
        make_mikasa_env("RememberColor3-VLA-v0", told_answer=True)
    assert "--env.told_answer=True" in MikasaEnv(task=TASK, told_answer=True).cli_args()
