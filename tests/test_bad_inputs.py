"""Bad input gets a clear error that names the key, the expected and the received value (or a documented,
tested default), through LeRobot's public API: the processors, select_action, forward, from_pretrained
and make_policy."""

import json
import logging

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.envs.configs import PushtEnv
from lerobot.policies import factory
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.utils.constants import OBS_LANGUAGE_TOKENS
from safetensors.torch import load_file, save_file

from helpers import (
    IMAGE_KEY,
    SCHEMAS,
    make_config,
    make_policy,
    noise_for,
    observation_batch,
    prepared,
    processors,
    training_batch,
    write_dataset,
)
from lerobot_policy_memoryvla import MemoryVLAConfig, MemoryVLAPolicy
from lerobot_policy_memoryvla.processor_memoryvla import MemoryVLAPromptTokenizerStep


@pytest.fixture(scope="module")
def policy():
    return make_policy(n_action_steps=1).eval()


@pytest.fixture(scope="module")
def preprocessor(policy):
    return processors(policy.config)[0]


def act(policy, batch, seed=0):
    policy.reset()
    with torch.inference_mode():
        rows = batch[OBS_LANGUAGE_TOKENS].shape[0]
        return policy.select_action(batch, noise=noise_for(policy, rows, seed))


# Observations ------------------------------------------------------------------------------------------


def test_missing_camera(policy, preprocessor):
    raw = observation_batch(policy.config)
    image = raw.pop(IMAGE_KEY)
    raw["observation.images.wrist"] = image
    with pytest.raises(KeyError, match=r"Camera 'observation.image' not in the observation"):
        preprocessor(raw)
    batch = prepared(policy, observation_batch(policy.config))
    batch["observation.images.wrist"] = batch.pop(IMAGE_KEY)
    with pytest.raises(KeyError, match=r"no camera 'observation.image'.*\['observation.images.wrist'\]"):
        act(policy, batch)


def test_channel_last_image(policy, preprocessor):
    raw = observation_batch(policy.config)
    raw[IMAGE_KEY] = raw[IMAGE_KEY].permute(0, 2, 3, 1)  # [B, H, W, 3]
    with pytest.raises(ValueError, match=r"'observation.image'.*got shape \(2, 64, 64, 3\).*channel-last"):
        preprocessor(raw)
    batch = prepared(policy, observation_batch(policy.config))
    batch[IMAGE_KEY] = batch[IMAGE_KEY].permute(0, 2, 3, 1)
    with pytest.raises(ValueError, match="channel-last"):
        act(policy, batch)


def test_uint8_images_are_converted_by_the_preprocessor_and_refused_by_the_policy(policy, preprocessor):
    raw = observation_batch(policy.config)
    as_uint8 = (raw[IMAGE_KEY] * 255).round().to(torch.uint8)
    reference = act(policy, preprocessor({**raw, IMAGE_KEY: as_uint8.float() / 255}))
    converted = act(policy, preprocessor({**raw, IMAGE_KEY: as_uint8}))
    torch.testing.assert_close(converted, reference, rtol=0, atol=0)
    batch = prepared(policy, raw)
    batch[IMAGE_KEY] = as_uint8
    with pytest.raises(TypeError, match=r"'observation.image' is uint8.*divide by 255"):
        act(policy, batch)


def test_0_255_float_images(policy, preprocessor):
    raw = observation_batch(policy.config)
    raw[IMAGE_KEY] = raw[IMAGE_KEY] * 255
    with pytest.raises(ValueError, match=r"values in \[0, 1\], got values in \[.*, 25\d\].*divide by 255"):
        preprocessor(raw)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_image(policy, preprocessor, bad):
    raw = observation_batch(policy.config)
    raw[IMAGE_KEY][1, 0, 3, 3] = bad
    with pytest.raises(ValueError, match=r"'observation.image' holds 1 NaN/inf"):
        preprocessor(raw)
    batch = prepared(policy, observation_batch(policy.config))
    batch[IMAGE_KEY][0, 2, 0, 0] = bad
    with pytest.raises(ValueError, match="NaN/inf"):
        act(policy, batch)


def test_five_dimensional_image_at_inference(policy):
    batch = prepared(policy, observation_batch(policy.config))
    batch[IMAGE_KEY] = batch[IMAGE_KEY][:, None]
    with pytest.raises(ValueError, match=r"must be \[B, 3, H, W\].*got shape \(2, 1, 3, 64, 64\)"):
        act(policy, batch)
    with pytest.raises(ValueError, match=r"must be \[B, 3, H, W\]"):
        policy.predict_action_chunk(batch)


def test_missing_task(policy, preprocessor):
    raw = observation_batch(policy.config)
    del raw["task"]
    with pytest.raises(KeyError, match=r"no 'task' \(the language instruction"):
        preprocessor(raw)
    raw["task"] = 3
    with pytest.raises(TypeError, match="'task' must be a string or a list of strings, got 3"):
        preprocessor(raw)


def test_empty_task_is_allowed_with_one_warning(policy, caplog):
    preprocessor = processors(policy.config)[0]  # a fresh step: the warning is once per step
    raw = observation_batch(policy.config, tasks=["", ""])
    with caplog.at_level(logging.WARNING):
        first = act(policy, preprocessor(raw))
        act(policy, preprocessor(raw))
    warnings = [r for r in caplog.records if "Empty 'task'" in r.getMessage()]
    assert len(warnings) == 1
    assert torch.isfinite(first).all()


def test_state_of_another_dimension_is_ignored():
    config = make_config(n_action_steps=1)
    config.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (8,))
    torch.manual_seed(0)
    policy = MemoryVLAPolicy(config, load_pretrained_weights=False).eval()
    preprocessor = processors(config)[0]
    raw = observation_batch(config)
    without = act(policy, preprocessor(raw))
    with_state = act(policy, preprocessor({**raw, "observation.state": torch.randn(2, 5)}))
    torch.testing.assert_close(with_state, without, rtol=0, atol=0)  # MemoryVLA reads no state


# Checkpoints -------------------------------------------------------------------------------------------


@pytest.fixture
def checkpoint(tmp_path):
    """A full checkpoint folder: config, weights and both processors (7-D actions, gripper 6)."""
    policy = make_policy(gripper_index=6)
    policy.save_pretrained(tmp_path)
    for pipeline in processors(policy.config):
        pipeline.save_pretrained(tmp_path)
    return tmp_path


def test_complete_checkpoint_loads(checkpoint):
    assert isinstance(MemoryVLAPolicy.from_pretrained(checkpoint), MemoryVLAPolicy)


def test_missing_weights(checkpoint):
    (checkpoint / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=r"has no model.safetensors"):
        MemoryVLAPolicy.from_pretrained(checkpoint)


def test_truncated_weights(checkpoint):
    weights = checkpoint / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"model.safetensors \(\d+ bytes\) is not a readable.*truncated"):
        MemoryVLAPolicy.from_pretrained(checkpoint)


def test_config_of_another_policy_type(tmp_path):
    DiffusionConfig(push_to_hub=False)._save_pretrained(tmp_path)
    assert json.loads((tmp_path / "config.json").read_text())["type"] == "diffusion"
    with pytest.raises(TypeError, match=r"holds a 'diffusion' policy, not a MemoryVLA one"):
        MemoryVLAPolicy.from_pretrained(tmp_path)


def _edit_pipeline(folder, name, edit):
    path = folder / f"{name}.json"
    spec = json.loads(path.read_text())
    edit(spec["steps"])
    path.write_text(json.dumps(spec))


@pytest.mark.parametrize(
    ("pipeline", "step"),
    [
        ("policy_postprocessor", "unnormalizer_processor"),
        ("policy_postprocessor", "memoryvla_binarize_gripper"),
        ("policy_preprocessor", "memoryvla_prompt_tokenizer"),
        ("policy_preprocessor", "memoryvla_resize_image"),
    ],
)
def test_processor_json_that_misses_a_step(checkpoint, pipeline, step):
    def drop(steps):
        steps[:] = [s for s in steps if s["registry_name"] != step]

    _edit_pipeline(checkpoint, pipeline, drop)
    with pytest.raises(ValueError, match=rf"{pipeline}.json lacks the step\(s\) \['{step}'\]"):
        MemoryVLAPolicy.from_pretrained(checkpoint)


def test_unnormalizer_without_action_statistics(checkpoint):
    state = next(checkpoint.glob("policy_postprocessor_step_*_unnormalizer_processor.safetensors"))
    save_file({k: v for k, v in load_file(state).items() if not k.startswith("action.")}, state)
    with pytest.raises(ValueError, match=r"'unnormalizer_processor' has no \['action.q01', 'action.q99'\]"):
        MemoryVLAPolicy.from_pretrained(checkpoint)


def test_processor_for_another_camera(checkpoint):
    def other_camera(steps):
        for s in steps:
            if s["registry_name"] == "memoryvla_resize_image":
                s["config"]["image_key"] = "observation.images.wrist"

    _edit_pipeline(checkpoint, "policy_preprocessor", other_camera)
    with pytest.raises(
        ValueError, match=r"reads camera 'observation.images.wrist' at 64 px.*'observation.image'"
    ):
        MemoryVLAPolicy.from_pretrained(checkpoint)


def test_checkpoint_for_another_action_dimension_than_the_env(checkpoint):
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = checkpoint
    env = PushtEnv()  # 2-D actions; the checkpoint predicts 7-D
    with pytest.raises(
        ValueError, match=r"predicts 7-D actions, but output_features\['action'\] asks for 2-D"
    ):
        factory.make_policy(config, env_cfg=env)


# Datasets and training ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def libero_dataset(tmp_path_factory):
    return write_dataset(
        tmp_path_factory.mktemp("libero") / "data", "libero", episodes=1, length=4, use_videos=False
    )


def test_dataset_without_the_configured_camera(libero_dataset):
    config = MemoryVLAConfig(preset="tiny", device="cpu", image_key="observation.images.wrist")
    with pytest.raises(
        ValueError, match=r"'observation.images.wrist' is not a visual input.*observation.images.image"
    ):
        factory.make_policy(config, ds_meta=libero_dataset.meta)


def test_fps_that_differs_from_the_dataset(libero_dataset):
    config = MemoryVLAConfig(preset="tiny", device="cpu", fps=20.0)
    fps = SCHEMAS["libero"]["fps"]
    with pytest.raises(ValueError, match=rf"`fps` is 20.0 but the dataset records at {fps} fps"):
        factory.make_policy(config, ds_meta=libero_dataset.meta)
    config = MemoryVLAConfig(preset="tiny", device="cpu")
    assert factory.make_policy(config, ds_meta=libero_dataset.meta).config.fps == fps


def test_timestamps_that_are_not_whole_frames():
    policy = make_policy()
    batch = prepared(policy, training_batch(policy.config))
    batch["timestamp"] = torch.tensor([0.3, 0.35])  # fps 10: frame 3.5 does not exist
    with pytest.raises(ValueError, match=r"Timestamp 0.3500 s x fps 10.0 = 3.500 is not a whole frame"):
        policy.forward(batch)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_training_batch(bad):
    policy = make_policy()
    batch = prepared(policy, training_batch(policy.config))
    batch["index"] = torch.tensor([40, 41])
    batch["episode_index"] = torch.tensor([3, 3])
    actions = batch["action"].clone()
    batch["action"][1, 2, 0] = bad
    with pytest.raises(
        ValueError, match=r"'action' holds NaN/inf.*1 of 2 samples.*index \[41\], episode_index \[3\]"
    ):
        policy.forward(batch)
    batch["action"] = actions
    batch[IMAGE_KEY][0, 1, 0, 5, 5] = bad
    with pytest.raises(ValueError, match=r"Camera 'observation.image' holds 1 NaN/inf"):
        policy.forward(batch)


def test_tokenizer_path_that_does_not_exist_offline(tmp_path):
    missing = tmp_path / "no_tokenizer_here"
    with pytest.raises(
        OSError, match=rf"tokenizer from '{missing}'.*not a local directory.*HF_HUB_OFFLINE=1"
    ):
        MemoryVLAPromptTokenizerStep(tokenizer_name=str(missing))
    with pytest.raises(OSError, match=r"tokenizer from 'some-user/some-tokenizer'.*hub id.*HF_HUB_OFFLINE=1"):
        MemoryVLAPromptTokenizerStep(tokenizer_name="some-user/some-tokenizer")
    (tmp_path / "empty").mkdir()
    with pytest.raises(OSError, match=r"the local directory .*empty' holds no loadable tokenizer"):
        MemoryVLAPromptTokenizerStep(tokenizer_name=str(tmp_path / "empty"))


def test_llm_path_that_does_not_exist_offline(tmp_path):
    with pytest.raises(OSError, match=r"LLM config from '.*no_llm'.*HF_HUB_OFFLINE=1"):
        MemoryVLAConfig(preset="tiny", llm_name_or_path=str(tmp_path / "no_llm"))
