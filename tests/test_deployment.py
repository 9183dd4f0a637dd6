"""Deployment: the cached perception keys, real-time chunking (prefix guidance, the memory clock), the resets
of continuous deployments, bad input from a robot, and the simulated arm that lerobot-rollout drives."""

import json

import numpy as np
import pytest
import torch
from lerobot.policies.rtc import ActionQueue, RTCConfig

from helpers import IMAGE_KEY, episode, make_policy, noise_for, observation_batch, prepared
from lerobot_policy_memoryvla.envs.memory_suite import MemorySuiteArm, MemorySuiteArmConfig
from lerobot_policy_memoryvla.envs.memory_suite.env_config import STATE_NAMES
from lerobot_policy_memoryvla.envs.memory_suite.robot import COMMANDS

NO_CROP = {"augment_images": False}


# The perception attention's keys and values, once per call -------------------------------------------------


def test_the_cached_perception_keys_give_what_the_attention_module_computes():
    """The DiT's blocks apply their nn.MultiheadAttention weights in two halves; the result is the module's."""
    policy = make_policy(**NO_CROP).eval()
    net = policy.model.action_expert.net
    p = torch.randn(3, 16, policy.config.perceptual_dim)
    kv = net.perception_keys_values(p)
    projected = net.perception_embedder(p)
    for block, (k, v) in zip(net.blocks, kv, strict=True):
        x = torch.randn(3, 1 + policy.config.chunk_size, net.positional_embedding.shape[1])
        module = block.perception_attention(
            block.norm_perception(x), projected, projected, need_weights=False
        )[0]
        torch.testing.assert_close(block._perceive(x, k, v), module, atol=1e-5, rtol=1e-5)
        # stacked copies of the rows (guidance branches, repeated draws) read the same keys
        torch.testing.assert_close(block._perceive(torch.cat([x, x]), k, v), torch.cat([module, module]))


def test_the_keys_are_computed_once_per_call_not_once_per_denoising_pass():
    policy = make_policy(num_inference_steps=4, cfg_scale=1.5, **NO_CROP).eval()
    net = policy.model.action_expert.net
    calls = []
    embed = net.perception_embedder.forward
    net.perception_embedder.forward = lambda x: calls.append(x.shape[0]) or embed(x)
    with torch.inference_mode():
        policy.predict_action_chunk(episode(policy, 1)[0], noise=noise_for(policy, 2, 0))
    assert calls == [2]  # one projection of the 2 rows' tokens, for 4 steps x 2 guidance branches


# Real-time chunking --------------------------------------------------------------------------------------


def test_the_policy_offers_real_time_chunking_as_lerobot_rollout_checks_it():
    from lerobot.rollout.inference.rtc import supports_rtc_inference

    assert supports_rtc_inference(make_policy())


def test_prefix_guidance_reaches_the_prefix_where_its_weight_is_one_and_leaves_the_sample_where_zero():
    policy = make_policy(num_inference_steps=5, **NO_CROP).eval()
    expert, T, A = policy.model.action_expert, policy.config.chunk_size, policy.config.action_dim
    p, c = torch.randn(2, 16, policy.config.perceptual_dim), torch.randn(2, 1, policy.config.cognitive_dim)
    noise, prefix = torch.randn(2, T, A), torch.rand(2, T, A) * 2 - 1
    free = expert.sample(p, c, num_inference_steps=5, noise=noise)
    ones = expert.sample(
        p, c, num_inference_steps=5, noise=noise, prefix=prefix, prefix_weights=torch.ones(T)
    )
    zeros = expert.sample(
        p, c, num_inference_steps=5, noise=noise, prefix=prefix, prefix_weights=torch.zeros(T)
    )
    torch.testing.assert_close(ones, prefix, atol=1e-5, rtol=0)  # the last DDIM step returns x0 itself
    torch.testing.assert_close(zeros, free, atol=1e-5, rtol=0)  # eps -> x0 -> eps: rounding only
    half = torch.tensor([1.0] * 3 + [0.0] * (T - 3))
    frozen = expert.sample(p, c, num_inference_steps=5, noise=noise, prefix=prefix, prefix_weights=half)
    torch.testing.assert_close(frozen[:, :3], prefix[:, :3], atol=1e-5, rtol=0)
    assert not torch.allclose(frozen[:, 3:], prefix[:, 3:], atol=1e-2)  # the rest is sampled


def test_a_real_time_call_starts_its_chunk_with_the_previous_chunks_rest_over_the_delay():
    policy = make_policy(num_inference_steps=5, **NO_CROP).eval()
    policy.config.rtc_config = RTCConfig(execution_horizon=6)  # as lerobot-rollout sets it
    frames = episode(policy, 2, batch_size=1)
    with torch.inference_mode():
        first = policy.predict_action_chunk(frames[0], noise=noise_for(policy, 1, 0))
        left_over = first[0, 2:]  # two actions executed since the call began: 6 of 8 left
        guided = policy.predict_action_chunk(
            frames[1], inference_delay=2, prev_chunk_left_over=left_over, noise=noise_for(policy, 1, 1)
        )
    assert guided.shape == (1, policy.config.chunk_size, policy.config.action_dim)
    torch.testing.assert_close(guided[0, :2], left_over[:2], atol=1e-5, rtol=0)  # the delay: frozen
    with pytest.raises(ValueError, match=r"expected \[H, 7\]"):
        policy.predict_action_chunk(frames[1], prev_chunk_left_over=torch.zeros(6, 3))


def test_the_memory_clock_counts_the_actions_executed_between_real_time_calls():
    """RTC calls whenever its queue runs low: the timestep advances by the executed actions / stride."""
    policy = make_policy(memory_stride=4, n_action_steps=4, **NO_CROP).eval()
    frames = episode(policy, 4, batch_size=1)
    queue = ActionQueue(RTCConfig(execution_horizon=8))
    timesteps = []
    with torch.inference_mode():
        for k, executed in enumerate((0, 2, 6, 3)):
            for _ in range(executed):
                queue.get()
            left_over = queue.get_left_over()
            chunk = policy.predict_action_chunk(
                frames[k],
                inference_delay=1 if k else 0,
                prev_chunk_left_over=left_over,
                noise=noise_for(policy, 1, k),
            )
            timesteps.append(policy.rollout.timestep.item())
            queue.merge(
                chunk[0], chunk[0], real_delay=0, action_index_before_inference=queue.get_action_index()
            )
    assert timesteps == [0.0, 0.5, 2.0, 2.75]  # 0, then +2/4, +6/4, +3/4
    # a queue that ran dry hands back only padding: the whole chunk (8) was executed
    for _ in range(8):
        queue.get()
    with torch.inference_mode():
        policy.predict_action_chunk(
            frames[0],
            prev_chunk_left_over=torch.zeros(8, policy.config.action_dim),
            noise=noise_for(policy, 1, 9),
        )
    assert policy.rollout.timestep.item() == 2.75 + 8 / 4


def test_a_chunk_that_holds_still_at_its_end_is_not_matched_too_early():
    from dataclasses import replace

    from lerobot_policy_memoryvla.rollout import RolloutState

    policy = make_policy()
    memory = policy.model.memory.empty_state(1)
    state = RolloutState.start(memory, torch.ones(1, dtype=torch.long), torch.zeros(1), (8, 4, 7, 8))
    hold = torch.full((7,), 0.3)
    chunk = torch.cat([torch.randn(4, 7), hold.expand(4, 7)])[None]  # moves, then holds for four steps
    state = replace(state, chunk=chunk)
    rest_of_two = torch.cat([hold.expand(2, 7), torch.zeros(8, 7)])[None]  # zero-padded to 10 rows
    assert state.executed_since_last_call(rest_of_two).item() == 6.0  # not 4 or 5, where holds also start
    rest_of_four = torch.cat([hold.expand(4, 7), torch.zeros(6, 7)])[None]
    assert state.executed_since_last_call(rest_of_four).item() == 4.0


# Continuous deployments ----------------------------------------------------------------------------------


def test_a_new_instruction_starts_a_new_memory_for_that_row_only():
    policy = make_policy(n_action_steps=1, chunk_size=2, **NO_CROP).eval()
    config = policy.config
    with torch.inference_mode():
        for step in range(3):
            policy.select_action(prepared(policy, observation_batch(config, 2, seed=step, tasks=["a", "b"])))
        assert policy.rollout.calls.tolist() == [3, 3]
        policy.select_action(prepared(policy, observation_batch(config, 2, seed=3, tasks=["a", "c"])))
    assert policy.rollout.calls.tolist() == [4, 1]  # row 1 restarted at the change, row 0 went on
    assert policy.rollout.memory.cognitive.lengths.tolist() == [4, 1]
    assert policy.rollout.timestep.tolist() == [3.0, 0.0]


def test_reset_on_task_change_can_be_turned_off():
    policy = make_policy(n_action_steps=1, chunk_size=2, reset_on_task_change=False, **NO_CROP).eval()
    with torch.inference_mode():
        for step, task in enumerate("abc"):
            policy.select_action(
                prepared(policy, observation_batch(policy.config, 1, seed=step, tasks=[task]))
            )
    assert policy.rollout.calls.tolist() == [3]


def test_a_continuous_deployment_starts_a_fresh_memory_every_n_calls():
    policy = make_policy(n_action_steps=2, reset_every_calls=3, **NO_CROP).eval()
    frames = episode(policy, 14, batch_size=1)
    calls = []
    with torch.inference_mode():
        for frame in frames:
            policy.select_action(frame)
            calls.append(policy.rollout.calls.item())
    # a call every 2 steps; after the third call's two steps the next call restarts the row
    assert calls == [1, 1, 2, 2, 3, 3, 1, 1, 2, 2, 3, 3, 1, 1]
    with pytest.raises(ValueError, match="reset_every_calls"):
        make_policy(reset_every_calls=0)


# Bad input from a robot ----------------------------------------------------------------------------------


def test_bad_robot_input_stops_before_any_row_or_the_next_episode_is_touched():
    policy = make_policy(n_action_steps=1, chunk_size=2, **NO_CROP).eval()
    frames = episode(policy, 3)
    with torch.inference_mode():
        policy.select_action(frames[0])
        before = {k: v.clone() for k, v in policy.episode_state().items()}
        nan = {**frames[1], IMAGE_KEY: frames[1][IMAGE_KEY].clone()}
        nan[IMAGE_KEY][1, 0, 0, 0] = float("nan")
        with pytest.raises(ValueError, match="NaN"):
            policy.select_action(nan)
        renamed = {("observation.images.front" if k == IMAGE_KEY else k): v for k, v in frames[1].items()}
        with pytest.raises(KeyError, match="observation.images.front"):
            policy.select_action(renamed)
        after = policy.episode_state()
    assert before.keys() == after.keys() and all(torch.equal(before[k], after[k]) for k in before)


def test_a_robot_frame_of_another_size_is_resized_and_its_state_is_not_read():
    policy = make_policy(**NO_CROP).eval()
    raw = observation_batch(policy.config, 1)
    raw[IMAGE_KEY] = torch.rand(1, 3, 96, 128)  # another camera's resolution
    raw["observation.state"] = torch.full((1, 6), float("nan"))  # a broken joint sensor
    with torch.inference_mode():
        action = policy.select_action(prepared(policy, raw))
    assert action.shape == (1, 7) and torch.isfinite(action).all()


# The simulated arm ---------------------------------------------------------------------------------------


def test_the_simulated_arm_exposes_a_camera_and_joints_and_resets_its_scene_when_driven_home(tmp_path):
    log = tmp_path / "outcomes.jsonl"
    arm = MemorySuiteArm(MemorySuiteArmConfig(task="ShellGame", seed=7, outcome_log=str(log)))
    assert arm.observation_features["front"] == (64, 64, 3)
    assert [k for k in arm.observation_features if k != "front"] == [f"{n}.pos" for n in STATE_NAMES]
    assert list(arm.action_features) == list(COMMANDS)
    with pytest.raises(ConnectionError):
        arm.get_observation()
    arm.connect()
    try:
        first = arm.get_observation()
        assert first["front"].dtype == np.uint8 and isinstance(first["x.pos"], float)
        home = {k: v for k, v in first.items() if k.endswith(".pos")}
        arm.send_action(home)  # nothing acted yet: the scene stays
        assert np.array_equal(arm.get_observation()["front"], first["front"])
        for _ in range(60):  # past ShellGame's 40 steps: the scene ends, then the arm holds still
            arm.send_action(dict.fromkeys(COMMANDS, 0.0))
        lines = [json.loads(line) for line in log.read_text().splitlines()]
        assert lines == [{"seed": 7, "success": False, "finished": True, "steps": 40}]
        arm.send_action(home)  # lerobot-rollout drives it home between episodes: a new scene, seed 8
        arm.send_action(dict.fromkeys(COMMANDS, 0.0))
        with pytest.raises(KeyError, match="gripper"):
            arm.send_action({"x.vel": 0.0})
        with pytest.raises(ValueError, match="non-finite"):
            arm.send_action(dict.fromkeys(COMMANDS, float("nan")))
    finally:
        arm.disconnect()
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    assert lines[1] == {"seed": 8, "success": False, "finished": False, "steps": 1}  # cut short
    assert not arm.is_connected


def test_lerobots_async_policy_server_does_not_serve_plugin_policies():
    """docs/deployment.md: use lerobot-rollout with real-time chunking instead (this fails, and the page is
    out of date, once LeRobot serves plugin policies)."""
    from lerobot.async_inference.constants import SUPPORTED_POLICIES

    assert "memoryvla" not in SUPPORTED_POLICIES


def test_a_call_that_a_reset_overtook_leaves_the_new_episode_an_empty_memory():
    """lerobot-rollout's RTC thread may be inside predict_action_chunk when the strategy resets the policy."""
    policy = make_policy(**NO_CROP).eval()
    frames = episode(policy, 3, batch_size=1)
    with torch.inference_mode():
        policy.predict_action_chunk(frames[0])
        cognition = policy.model.cognition.forward
        policy.model.cognition.forward = lambda *a, **k: (policy.reset(), cognition(*a, **k))[1]
        policy.predict_action_chunk(frames[1])  # the episode ends while this call runs
        policy.model.cognition.forward = cognition
        assert policy.rollout is None  # the next episode starts empty, without the stale call's entry
        policy.predict_action_chunk(frames[2])
    assert policy.rollout.calls.tolist() == [1] and policy.rollout.memory.cognitive.lengths.tolist() == [1]


def saved_front_camera_policy(folder):
    """A tiny policy reading the simulated arm's camera, saved with its processors."""
    from helpers import processors

    policy = make_policy(**NO_CROP)
    policy.config.input_features = {"observation.images.front": policy.config.input_features[IMAGE_KEY]}
    policy.save_pretrained(folder)
    for pipeline in processors(policy.config):
        pipeline.save_pretrained(folder)
    return folder


# episodic resets at the start and before each of its 2 episodes; the continuous strategies only at the start
RESETS = {"base": 1, "sentry": 1, "highlight": 1, "episodic": 3}


@pytest.mark.slow
@pytest.mark.parametrize("strategy", sorted(RESETS))
def test_each_rollout_strategy_clears_the_memory_where_it_resets_the_engine_and_nowhere_else(
    tmp_path, monkeypatch, strategy
):
    """lerobot-rollout in process (sync inference, the simulated arm), every full reset of the policy
    counted; dagger needs a teleoperator and is not run (docs/deployment.md reads its resets). The episodic
    run also shows each episode as one scene played to its end and recorded."""
    import sys

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.scripts.lerobot_rollout import rollout

    from lerobot_policy_memoryvla import MemoryVLAPolicy

    resets, reset = [], MemoryVLAPolicy.reset

    def counted(self, env_ids=None):
        resets.append(env_ids)
        return reset(self, env_ids)

    monkeypatch.setattr(MemoryVLAPolicy, "reset", counted)
    log = tmp_path / "outcomes.jsonl"
    args = [
        "--robot.type=memory_suite_arm",
        "--robot.seed=100000",
        f"--robot.outcome_log={log}",
        f"--policy.path={saved_front_camera_policy(tmp_path / 'policy')}",
        f"--strategy.type={strategy}",
        "--inference.type=sync",
        "--fps=20",
        "--play_sounds=false",
        "--device=cpu",
    ]
    if strategy != "base":  # the others record
        args += [
            f"--dataset.repo_id=local/rollout_{strategy}",
            f"--dataset.root={tmp_path / 'rollout'}",
            "--dataset.single_task=Touch the cup that hides the ball.",
            "--dataset.push_to_hub=false",
            "--dataset.num_episodes=2",
            # 80 ticks for ShellGame's 40 steps (then the arm holds): room for an RTC thread slowed by a busy machine
            "--dataset.episode_time_s=4",
            "--dataset.reset_time_s=0",
        ]
    if strategy != "episodic":
        args.append("--duration=3")
    monkeypatch.setattr(sys, "argv", ["lerobot-rollout", *args])
    rollout()
    assert resets == [None] * RESETS[strategy]
    if strategy == "episodic":
        lines = [json.loads(line) for line in log.read_text().splitlines()]
        # each episode one scene from the next seed, played to its end, the policy reset between them
        assert [(x["seed"], x["finished"], x["steps"]) for x in lines] == [
            (100000, True, 40),
            (100001, True, 40),
        ]
        recorded = LeRobotDataset(f"local/rollout_{strategy}", root=tmp_path / "rollout")
        assert recorded.meta.total_episodes == 2
        assert {"observation.images.front", "observation.state", "action"} <= set(recorded.meta.features)


@pytest.mark.slow
def test_lerobot_rollout_with_real_time_chunking_drives_the_arm_episode_by_episode_and_records_them(tmp_path):
    """The lerobot-rollout CLI itself, its RTC engine's thread calling predict_action_chunk (the sync engine
    runs through the same CLI code in the strategy test above)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from helpers import BIN, run

    saved_front_camera_policy(tmp_path / "policy")
    log = tmp_path / "outcomes.jsonl"
    run(
        str(BIN / "lerobot-rollout"),
        "--robot.type=memory_suite_arm",
        "--robot.seed=100000",
        f"--robot.outcome_log={log}",
        f"--policy.path={tmp_path / 'policy'}",
        "--strategy.type=episodic",
        "--inference.type=rtc",
        "--inference.queue_threshold=4",
        "--inference.rtc.execution_horizon=6",
        "--fps=20",
        "--dataset.repo_id=local/rollout_shellgame",
        f"--dataset.root={tmp_path / 'rollout'}",
        "--dataset.num_episodes=2",
        # 80 ticks for ShellGame's 40 steps (then the arm holds): room for an RTC thread slowed by a busy machine
        "--dataset.episode_time_s=4",
        "--dataset.reset_time_s=0",
        "--dataset.single_task=Touch the cup that hides the ball.",
        "--dataset.push_to_hub=false",
        "--play_sounds=false",
        "--device=cpu",
    )
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    # each episode is one scene, from the next seed, played to its end (a touch or the 40-step limit): the
    # policy was reset between them. RTC's actions depend on the measured inference delay, so on a busy
    # machine a scene can end on a touch a step earlier than the time limit; the sync test pins 40.
    assert [(line["seed"], line["finished"]) for line in lines] == [(100000, True), (100001, True)]
    assert all(0 < line["steps"] <= 40 for line in lines), lines
    recorded = LeRobotDataset("local/rollout_shellgame", root=tmp_path / "rollout")
    assert recorded.meta.total_episodes == 2
    assert {"observation.images.front", "observation.state", "action"} <= set(recorded.meta.features)


def test_the_padding_of_a_short_left_over_is_not_a_prefix_to_follow():
    """LeRobot pads a left-over shorter than the execution horizon with zeros; with a long measured delay
    the frozen prefix would reach into them and stop the arm mid-chunk."""
    policy = make_policy(num_inference_steps=5, **NO_CROP).eval()
    frames = episode(policy, 2, batch_size=1)
    with torch.inference_mode():
        first = policy.predict_action_chunk(frames[0], noise=noise_for(policy, 1, 0))
        left_over = torch.cat([first[0, 6:], torch.zeros(6, 7)])  # 2 real actions, padded to 8
        prefix, weights = policy._rtc_prefix(left_over[None], 6, torch.tensor([2.0]))
        assert weights[0, :2].tolist() == [1.0, 1.0] and weights[0, 2:].abs().sum() == 0
        chunk = policy.predict_action_chunk(
            frames[1], inference_delay=6, prev_chunk_left_over=left_over, noise=noise_for(policy, 1, 1)
        )
    torch.testing.assert_close(chunk[0, :2], first[0, 6:], atol=1e-5, rtol=0)  # the real rest: frozen
    assert chunk[0, 2:6].abs().max() > 1e-2  # not pinned to the padding's zeros


def test_a_first_call_on_the_finished_episodes_last_frame_writes_nothing():
    """LeRobot's RTC engine keeps its last observation across the reset between episodes."""
    policy = make_policy(**NO_CROP).eval()
    frames = episode(policy, 3, batch_size=1)
    with torch.inference_mode():
        policy.predict_action_chunk(frames[0])
        policy.predict_action_chunk(frames[1])  # the finished episode's last frame
        policy.reset()
        chunk = policy.predict_action_chunk(frames[1])  # the new episode's first call, on that frame
        assert chunk.shape == (1, 8, 7) and policy.rollout.calls.tolist() == [0]
        assert policy.rollout.memory.cognitive.lengths.tolist() == [0]  # nothing of the old scene stored
        policy.predict_action_chunk(frames[2])  # the first fresh frame: the episode's first memory step
    assert policy.rollout.calls.tolist() == [1] and policy.rollout.timestep.tolist() == [0.0]
