"""Pre/post-processors: Prismatic prompt tokenisation, resizing, quantile normalisation, gripper handling."""

import logging

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from lerobot.processor import PolicyProcessorPipeline, ProcessorStepRegistry
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from tokenizers import Tokenizer, models, pre_tokenizers
from transformers import PreTrainedTokenizerFast

from helpers import IMAGE_KEY, action_stats, make_config, processors, training_batch, write_dataset
from lerobot_policy_memoryvla.processor_memoryvla import (
    PROMPT_TEMPLATE,
    MemoryVLABinarizeGripperStep,
    MemoryVLACenterCropStep,
    MemoryVLAPromptTokenizerStep,
    MemoryVLAResizeImageStep,
    build_byte_level_tokenizer,
    make_memoryvla_pre_post_processors,
    required_processor_steps,
)


def decode(tokenizer, ids):
    return tokenizer.decode(ids, skip_special_tokens=False)


def test_prompt_is_bos_prismatic_prompt_eos_then_right_padding():
    tokenizer = build_byte_level_tokenizer()
    step = MemoryVLAPromptTokenizerStep(tokenizer=tokenizer, max_length=96)
    out = step._tokenize_text(["Put The Bowl on the plate", "go"])
    ids, mask = out["input_ids"], out["attention_mask"]
    assert ids.shape == mask.shape == (2, 96)
    for row, task in enumerate(["put the bowl on the plate", "go"]):
        n = int(mask[row].sum())
        assert mask[row, :n].all() and not mask[row, n:].any()  # right padding
        assert ids[row, 0] == tokenizer.bos_token_id and ids[row, n - 1] == tokenizer.eos_token_id
        assert (ids[row, n:] == tokenizer.pad_token_id).all()
        assert decode(tokenizer, ids[row, 1 : n - 1].tolist()) == PROMPT_TEMPLATE.format(task)
    assert PROMPT_TEMPLATE.format("x") == "In: What action should the robot take to x?\nOut: "


def test_long_prompts_are_cut_but_keep_eos_and_say_so_once(caplog):
    tokenizer = build_byte_level_tokenizer()
    with caplog.at_level(logging.WARNING):
        MemoryVLAPromptTokenizerStep(tokenizer=tokenizer, max_length=64)._tokenize_text(["go"])
        assert not caplog.records  # nothing cut, nothing said
        step = MemoryVLAPromptTokenizerStep(tokenizer=tokenizer, max_length=16)
        out = step._tokenize_text(["a very long instruction that cannot fit", "another"])
        step._tokenize_text(["a third"])
    assert out["attention_mask"].all()
    assert out["input_ids"][0, -1] == tokenizer.eos_token_id
    [warning] = [record.getMessage() for record in caplog.records]  # once: training would say it every batch
    assert "'a very long instruction that cannot fit'" in warning and "max_length=16" in warning


def test_tokenizer_without_bos_or_pad_uses_eos():
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    backend = Tokenizer(models.BPE(vocab={ch: i for i, ch in enumerate(alphabet)}, merges=[]))
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend, eos_token="<|end|>")
    step = MemoryVLAPromptTokenizerStep(tokenizer=tokenizer, max_length=80)
    out = step._tokenize_text(["go"])
    eos = tokenizer.eos_token_id
    n = int(out["attention_mask"][0].sum())
    assert out["input_ids"][0, 0] == eos and out["input_ids"][0, n - 1] == eos
    assert (out["input_ids"][0, n:] == eos).all()


def test_tokenizer_from_a_local_directory_offline(tmp_path):
    build_byte_level_tokenizer().save_pretrained(tmp_path / "tok")
    from_dir = MemoryVLAPromptTokenizerStep(tokenizer_name=str(tmp_path / "tok"), max_length=64)
    in_code = MemoryVLAPromptTokenizerStep(tokenizer=build_byte_level_tokenizer(), max_length=64)
    a, b = from_dir._tokenize_text(["open the drawer"]), in_code._tokenize_text(["open the drawer"])
    assert torch.equal(a["input_ids"], b["input_ids"])


def test_pipeline_reloads_from_json_without_the_tokenizer_source(tmp_path):
    build_byte_level_tokenizer().save_pretrained(tmp_path / "tok")
    config = make_config(tokenizer_name_or_path=str(tmp_path / "tok"))
    pre, post = processors(config)
    pre.save_pretrained(tmp_path / "ckpt")
    post.save_pretrained(tmp_path / "ckpt")
    (tmp_path / "tok" / "tokenizer.json").unlink()  # the source is gone; the checkpoint is self-contained
    reloaded = PolicyProcessorPipeline.from_pretrained(
        tmp_path / "ckpt", config_filename="policy_preprocessor.json"
    )
    obs = {IMAGE_KEY: torch.rand(1, 3, 96, 96), "task": ["stack the cups"]}
    a, b = pre(dict(obs)), reloaded(dict(obs))
    assert torch.equal(a[OBS_LANGUAGE_TOKENS], b[OBS_LANGUAGE_TOKENS])
    assert torch.equal(a[OBS_LANGUAGE_ATTENTION_MASK], b[OBS_LANGUAGE_ATTENTION_MASK])
    torch.testing.assert_close(a[IMAGE_KEY], b[IMAGE_KEY])


def test_untrained_step_without_tokenizer_fails_clearly():
    with pytest.raises(RuntimeError, match="no tokenizer"):
        MemoryVLAPromptTokenizerStep(max_length=16)._tokenize_text(["x"])


def test_resize_handles_inference_and_window_batches():
    step = MemoryVLAResizeImageStep(image_key=IMAGE_KEY, size=32)
    for shape in [(2, 3, 96, 96), (2, 4, 3, 96, 96)]:
        out = step.observation({IMAGE_KEY: torch.rand(*shape)})[IMAGE_KEY]
        assert out.shape == (*shape[:-2], 32, 32) and out.min() >= 0 and out.max() <= 1
    with pytest.raises(KeyError, match="observation.images.top"):
        MemoryVLAResizeImageStep(image_key="observation.images.top", size=32).observation({IMAGE_KEY: None})


def test_preprocessor_output_for_inference():
    config = make_config()
    pre, _ = processors(config)
    batch = pre({IMAGE_KEY: torch.rand(3, 96, 96), "task": "pick the cup"})  # unbatched, as from a robot
    assert batch[IMAGE_KEY].shape == (1, 3, 64, 64)
    assert batch[OBS_LANGUAGE_TOKENS].shape == (1, config.tokenizer_max_length)


@pytest.mark.parametrize("augment", [True, False])
def test_a_model_trained_with_random_crops_sees_the_centre_crop_at_inference(augment, tmp_path):
    """The authors' evaluation: resize, then the centre 90% of the area resized back (the random crops'
    scale); a training batch (it has actions) is left to the policy's own random crops."""
    config = make_config(augment_images=augment, image_size=64)
    pre, post = processors(config)
    names = [type(step)._registry_name for step in pre.steps]
    assert ("memoryvla_center_crop" in names) == augment
    assert ("memoryvla_center_crop" in required_processor_steps(config)["policy_preprocessor"]) == augment
    image = torch.rand(1, 3, 64, 64)
    seen = pre({IMAGE_KEY: image.clone(), "task": "pick"})[IMAGE_KEY]
    side = int(64 * 0.9**0.5)  # 60 px: 90% of the area, rounded down as the authors' evaluation does
    start = (64 - side) // 2
    cropped = F.interpolate(
        image[..., start : start + side, start : start + side], size=64, mode="bicubic", antialias=True
    )
    if augment:
        torch.testing.assert_close(seen, cropped.clamp(0, 1))
    else:
        torch.testing.assert_close(seen, image)
    raw = training_batch(config, batch_size=1)
    torch.testing.assert_close(pre(raw)[IMAGE_KEY], raw[IMAGE_KEY])  # training: not cropped here
    # The step travels with the checkpoint.
    pre.save_pretrained(tmp_path)
    reloaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    torch.testing.assert_close(reloaded({IMAGE_KEY: image.clone(), "task": "pick"})[IMAGE_KEY], seen)
    step = MemoryVLACenterCropStep(image_key=IMAGE_KEY)
    rows = torch.rand(2, 3, 64, 64)
    together = step.observation({IMAGE_KEY: rows})[IMAGE_KEY]
    for row in range(2):  # each row as if it were alone
        assert torch.equal(
            together[row : row + 1], step.observation({IMAGE_KEY: rows[row : row + 1]})[IMAGE_KEY]
        )
    with pytest.raises(ValueError, match="area"):
        MemoryVLACenterCropStep(area=1.5)


def stats_with(q01, q99, low, high):
    stats = action_stats(len(q01))
    stats["action"].update(q01=np.array(q01), q99=np.array(q99), min=np.array(low), max=np.array(high))
    return stats


def test_actions_are_quantile_normalised_and_clipped():
    config = make_config(action_dim=3)
    stats = stats_with([0.0, -2.0, 0.0], [1.0, 2.0, 10.0], [0.0, -3.0, 0.0], [1.0, 3.0, 10.0])
    pre, post = processors(config, stats)
    out = pre(
        {IMAGE_KEY: torch.rand(1, 3, 64, 64), "task": ["x"], "action": torch.tensor([[0.5, 3.0, 10.0]])}
    )
    torch.testing.assert_close(out["action"], torch.tensor([[0.0, 1.0, 1.0]]))  # 3.0 clipped at q99
    back = post(torch.tensor([[0.0, 2.0, -1.0]]))  # model outputs are clipped before unnormalising
    torch.testing.assert_close(back, torch.tensor([[0.5, 2.0, 0.0]]))


def test_gripper_is_left_unnormalised_and_binarised_on_output():
    config = make_config(action_dim=3, gripper_index=2)
    stats = stats_with([0.0, -2.0, 0.0], [1.0, 2.0, 0.9], [0.0, -3.0, 0.0], [1.0, 3.0, 1.0])
    pre, post = processors(config, stats)
    out = pre({IMAGE_KEY: torch.rand(1, 3, 64, 64), "task": ["x"], "action": torch.tensor([[1.0, 0.0, 0.7]])})
    torch.testing.assert_close(out["action"], torch.tensor([[1.0, 0.0, 0.7]]))  # gripper untouched
    back = post(torch.tensor([[0.0, 0.0, 0.6], [0.0, 0.0, 0.4]]))
    assert back[:, 2].tolist() == [1.0, 0.0]  # snapped at the midpoint of the gripper range [0, 1]
    normalised = make_config(action_dim=3, gripper_index=2, normalize_gripper=True, binarize_gripper=False)
    pre, post = processors(normalised, stats)
    out = pre(
        {IMAGE_KEY: torch.rand(1, 3, 64, 64), "task": ["x"], "action": torch.tensor([[1.0, 0.0, 0.45]])}
    )
    assert out["action"][0, 2].item() == pytest.approx(0.0)
    assert not any(isinstance(s, MemoryVLABinarizeGripperStep) for s in post.steps)


def test_binarize_step_for_signed_grippers():
    step = MemoryVLABinarizeGripperStep(index=1, low=-1.0, high=1.0)
    transition = policy_action_to_transition(torch.tensor([[0.3, 0.2], [0.3, -0.2]]))
    out = transition_to_policy_action(step(transition))
    assert out[:, 1].tolist() == [1.0, -1.0] and out[:, 0].tolist() == pytest.approx([0.3, 0.3])


def test_every_step_is_registered():
    config = make_config(gripper_index=6)
    pre, post = processors(config)
    for step in [*pre.steps, *post.steps]:
        assert ProcessorStepRegistry.get(getattr(type(step), "_registry_name", None) or "") is type(step)


def test_action_quantiles_are_those_of_the_whole_dataset(tmp_path):
    """Episodes moving left and right: LeRobot's averaged per-episode q01/q99 would clip most actions."""

    def action(episode, rng):  # episode 0 moves in [-1, -0.8], episode 1 in [0.8, 1]
        return [(-1 if episode == 0 else 1) * rng.uniform(0.8, 1.0), rng.uniform(-1, 1)]

    dataset = write_dataset(tmp_path / "data", "pusht", episodes=2, length=40, action_fn=action)
    meta = dataset.meta
    assert meta.stats["action"]["q01"][0] > -0.5  # the averaged percentile, far inside the data
    config = make_config(action_dim=2, image_size=96)
    pre, _ = make_memoryvla_pre_post_processors(config, meta.stats, meta)
    out = pre({IMAGE_KEY: torch.rand(1, 3, 96, 96), "task": ["x"], "action": torch.tensor([[-0.95, 0.0]])})
    assert -1.0 < out["action"][0, 0].item() < -0.8  # inside the global range, not clipped
    legacy = make_config(action_dim=2, image_size=96, global_action_quantiles=False)
    pre, _ = make_memoryvla_pre_post_processors(legacy, meta.stats, meta)
    out = pre({IMAGE_KEY: torch.rand(1, 3, 96, 96), "task": ["x"], "action": torch.tensor([[-0.95, 0.0]])})
    assert out["action"][0, 0].item() == -1.0  # clipped under stats.json's percentiles


@pytest.mark.parametrize("gripper_index", [None, 6])
def test_checked_steps_are_steps_the_factory_builds(gripper_index):
    config = make_config(gripper_index=gripper_index)
    required = required_processor_steps(config)
    for pipeline in processors(config):
        built = [type(step)._registry_name for step in pipeline.steps]
        assert set(required[pipeline.name]) <= set(built), (pipeline.name, built)
    assert ("memoryvla_binarize_gripper" in required["policy_postprocessor"]) == (gripper_index is not None)


def test_binarized_gripper_can_be_sent_in_the_envs_convention():
    # RLDS-style data (0 closed, 1 open) for LeRobot's LIBERO env (+1 closes, -1 opens).
    step = MemoryVLABinarizeGripperStep(index=1, low=0.0, high=1.0, outputs=[1.0, -1.0])
    out = step.transform(torch.tensor([[0.3, 0.2], [0.3, 0.8]]))
    assert out[:, 1].tolist() == [1.0, -1.0] and torch.equal(out[:, 0], torch.tensor([0.3, 0.3]))
    config = make_config(gripper_index=6, gripper_env_values=(1.0, -1.0))
    _, post = processors(config)
    binarize = next(s for s in post.steps if isinstance(s, MemoryVLABinarizeGripperStep))
    assert binarize.outputs == [1.0, -1.0]
    with pytest.raises(ValueError, match="outputs"):
        MemoryVLABinarizeGripperStep(outputs=[1.0])
