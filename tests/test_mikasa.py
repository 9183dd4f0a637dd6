"""Mikasa-Robo on the CPU (set up by `make mikasa`, which `make test` runs first): which tasks of the PyPI
release load, the VLA protocol's phases on RememberColor, the LeRobot wrapper (observations, no-op phases,
success, the failure breakdown), the scripted expert and its recorder, the env config, and end to end:
record -> lerobot-train -> lerobot-eval --env.type=mikasa."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.envs.factory import make_env_config
from lerobot.utils.constants import ACTION, OBS_STATE

from helpers import BIN, TINY_TRAIN, checkpoint, run
from lerobot_policy_memoryvla.envs import MikasaEnv, record
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.envs.mikasa.tasks import (
    CUE_STEPS,
    EMPTY_STEPS,
    HIDDEN_Z,
    VLA_TASKS,
    load_task_modules,
)

TASK = "RememberColor3-VLA-v0"
TOP = "observation.images.top"


@pytest.fixture(scope="module")
def env():
    env = make_mikasa_env(TASK)
    yield env
    env.close()


def test_the_modules_that_cannot_run_on_the_registrys_maniskill_are_reported_with_the_reason():
    loaded = load_task_modules()
    assert "remember_color" in loaded.modules and "intercept" in loaded.modules
    assert {"shell_game_touch", "remember_shape", "take_it_back"} <= set(loaded.failures)
    assert all("xmate3" in why for why in loaded.failures.values())
    assert set(VLA_TASKS) == {f"RememberColor{n}-VLA-v0" for n in (3, 5, 9)}
    assert all(name in gym.registry for name in VLA_TASKS)


def _on_table(env) -> dict[int, bool]:
    return {key: float(cube.pose.p[0, 2]) < 0.1 for key, cube in env.unwrapped.cubes.items()}


@pytest.mark.parametrize("seed", [0, 7])
def test_phases_show_the_cue_alone_then_nothing_then_every_cube(env, seed):
    env.reset(seed=seed)
    state = env.unwrapped.expert_state()
    cue_end, reveal = int(env.unwrapped.cue_end[0]), state["reveal_step"]
    assert CUE_STEPS[0] <= cue_end <= CUE_STEPS[1] and EMPTY_STEPS[0] <= reveal - cue_end <= EMPTY_STEPS[1]
    for step in range(reveal + 3):
        shown = _on_table(env)
        if step < cue_end:  # the target alone, in the centre
            assert shown == {key: key == state["target"] for key in shown}, step
            target = env.unwrapped.cubes[state["target"]].pose.p[0]
            assert torch.allclose(target[:2], torch.zeros(2), atol=1e-3)
        elif step < reveal:
            assert not any(shown.values()), step
        else:  # every cube, at its layout position, resting on the table
            assert all(shown.values()), step
            for key, cube in env.unwrapped.cubes.items():
                assert torch.allclose(cube.pose.p[0, :2], state["layout"][key][:2], atol=0.01)
        env.step(np.zeros(7, dtype=np.float32))
    hidden = [float(cube.pose.p[0, 2]) for cube in env.unwrapped.cubes.values()]
    assert max(hidden) < HIDDEN_Z  # nothing left up there once revealed


def test_the_layout_and_phases_are_set_by_the_seed(env):
    def episode(seed):
        env.reset(seed=seed)
        state = env.unwrapped.expert_state()
        return state["target"], state["reveal_step"], torch.stack(list(state["layout"].values()))

    a, b, c = episode(3), episode(3), episode(4)
    assert a[:2] == b[:2] and torch.equal(a[2], b[2])
    assert not torch.equal(a[2], c[2])


def test_observations_are_numpy_in_the_lerobot_layout_and_never_show_the_hidden_target(env):
    observation, info = env.reset(seed=1)
    assert set(observation) == {"pixels", "agent_pos"} and set(observation["pixels"]) == {"top"}
    image = observation["pixels"]["top"]
    assert image.shape == (128, 128, 3) and image.dtype == np.uint8 and image.std() > 10
    assert observation["agent_pos"].shape == (7,) and observation["agent_pos"].dtype == np.float32
    assert env.observation_space.contains(observation)
    assert info == {"is_success": False}
    assert "same color" in env.task_description()
    assert np.array_equal(env.render(), image)  # lerobot-eval's video frames: the top camera


def test_actions_are_ignored_until_the_cubes_appear_and_count_after(env):
    env.reset(seed=2)
    reveal = env.unwrapped.expert_state()["reveal_step"]
    start = env.unwrapped.expert_state()["tcp"].clone()
    push = np.array([1, 0, 0, 0, 0, 0, 0], dtype=np.float32)
    for _ in range(reveal):
        env.step(push)
    assert torch.allclose(env.unwrapped.expert_state()["tcp"], start, atol=5e-3)
    for _ in range(3):
        env.step(push)
    assert float(env.unwrapped.expert_state()["tcp"][0] - start[0]) > 0.05


def test_the_expert_succeeds_and_the_episode_ends_there(env, tmp_path):
    env.outcome_log = str(tmp_path / "outcomes.jsonl")
    try:
        for seed in (0, 1, 2):
            env.reset(seed=seed)
            for _ in range(25):
                _, _, terminated, truncated, info = env.step(env.expert_action())
                if terminated or truncated:
                    break
            assert terminated and info["is_success"], seed
    finally:
        env.outcome_log = None
    lines = [json.loads(line) for line in (tmp_path / "outcomes.jsonl").read_text().splitlines()]
    assert [line["outcome"] for line in lines] == ["success"] * 3 and [line["seed"] for line in lines] == [
        0,
        1,
        2,
    ]


def test_touching_another_cube_is_a_wrong_cube_failure(env):
    env.reset(seed=5)
    state = env.unwrapped.expert_state()
    other = next(key for key in state["layout"] if key != state["target"])
    for _ in range(25):  # the expert's controller, aimed at a wrong cube
        _, _, terminated, truncated, info = env.step(env.expert_action(cube=other))
        if terminated or truncated:
            break
    assert truncated and not terminated and not info["is_success"]
    assert env.outcome(False) == "wrong cube"


def test_the_recorder_writes_the_official_conversion_keys_and_counts_the_tries(tmp_path):
    dataset, tried = record(MikasaEnv(task=TASK), 2, tmp_path / "data", repo_id="local/rc3", progress=False)
    assert dataset.meta.total_episodes == 2 and tried == 2  # the expert does not fail on seeds 0 and 1
    assert {TOP, OBS_STATE, ACTION} <= set(dataset.meta.features)
    assert dataset.meta.fps == 20
    frame = dataset[0]
    assert frame[TOP].shape == (3, 128, 128) and frame[ACTION].shape == (7,)
    assert frame["task"].startswith("Observe the cube's color")
    # the first frames are the no-op phase: the expert stands still there
    assert torch.count_nonzero(frame[ACTION]) == 0


def test_env_config_features_and_clear_errors():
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
    with pytest.raises(ValueError, match="ShellGameTouch-v0"):
        make_mikasa_env("ShellGameTouch-v0")


def test_create_envs_gives_a_vector_env_with_the_wrist_camera_when_asked():
    envs = MikasaEnv(task=TASK, wrist_camera=True).create_envs(n_envs=2)
    vec = envs[TASK][0]
    try:
        observation, _ = vec.reset(seed=[10, 11])
        assert observation["pixels"]["top"].shape == (2, 128, 128, 3)
        assert observation["pixels"]["wrist"].shape == (2, 128, 128, 3)
        assert vec.call("_max_episode_steps") == (25, 25)
        assert list(vec.call("task_description"))[0].startswith("Observe")
    finally:
        vec.close()


@pytest.mark.slow
def test_record_train_and_lerobot_eval_end_to_end(tmp_path):
    record(MikasaEnv(task=TASK), 2, tmp_path / "data", repo_id="local/rc3", progress=False)
    run(
        str(BIN / "lerobot-train"),
        *TINY_TRAIN,
        "--dataset.repo_id=local/rc3",
        f"--dataset.root={tmp_path / 'data'}",
        "--policy.gripper_index=6",
        "--policy.memory_burn_in=1",
        "--steps=2",
        "--save_freq=2",
        f"--output_dir={tmp_path / 'train'}",
    )
    outcomes = tmp_path / "outcomes.jsonl"
    run(
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint(tmp_path / 'train')}",
        "--policy.device=cpu",
        "--env.type=mikasa",
        f"--env.task={TASK}",
        f"--env.outcome_log={outcomes}",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--eval.use_async_envs=false",
        "--seed=4242424242",
        f"--output_dir={tmp_path / 'eval'}",
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1 and len(info["per_task"]) == 1
    assert len(list((tmp_path / "eval" / "videos").rglob("*.mp4"))) == 1
    (line,) = [json.loads(line) for line in outcomes.read_text().splitlines()]
    assert line["seed"] == 4242424242  # the benchmark's evaluation seed reached the env
    assert line["outcome"] in {"success", "right cube", "wrong cube", "no cube"}
    assert info["overall"]["pc_success"] == 100.0 * line["success"]
