"""The plugin through LeRobot's own entry points: discovery, lerobot-train, resume, lerobot-eval."""

import importlib.metadata
import json

import pytest
from lerobot.configs.policies import PreTrainedConfig
from lerobot.processor import ProcessorStepRegistry

from helpers import BIN, TINY_TRAIN, checkpoint, run, write_dataset


def test_import_registers_the_policy_and_processor_steps():
    import lerobot_policy_memoryvla  # noqa: F401

    assert "memoryvla" in PreTrainedConfig.get_known_choices()
    for name in (
        "memoryvla_prompt_tokenizer",
        "memoryvla_resize_image",
        "memoryvla_clip_action",
        "memoryvla_binarize_gripper",
    ):
        assert ProcessorStepRegistry.get(name) is not None


def test_distribution_name_is_discoverable_by_lerobot():
    # lerobot imports every installed distribution whose name starts with "lerobot_policy_".
    names = {d.metadata["Name"] for d in importlib.metadata.distributions()}
    assert "lerobot_policy_memoryvla" in names


def test_lerobot_train_help_lists_memoryvla_fields():
    out = run(str(BIN / "lerobot-train"), "--policy.type=memoryvla", "--help").stdout
    for field in ("memory_length", "memory_type", "memory_consolidation", "preset", "cfg_scale"):
        assert f"--policy.{field}" in out


@pytest.mark.slow
@pytest.mark.parametrize("schema", ["libero", "bridge"])
def test_lerobot_train_saves_and_resumes(tmp_path, schema):
    write_dataset(tmp_path / "data", schema, episodes=2, length=10)
    out = tmp_path / "train"
    common = [f"--dataset.repo_id=local/{schema}", f"--dataset.root={tmp_path / 'data'}"]
    schedule = (
        ["--policy.scheduler=cosine", "--policy.scheduler_warmup_steps=2"] if schema == "libero" else []
    )
    run(
        str(BIN / "lerobot-train"),
        *TINY_TRAIN,
        *common,
        *schedule,
        "--steps=3",
        "--save_freq=3",
        f"--output_dir={out}",
    )
    model_dir = checkpoint(out)
    files = {f.name for f in model_dir.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "train_config.json",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= files
    assert any("prompt_tokenizer" in f for f in files)  # the tokenizer travels with the checkpoint
    assert json.loads((model_dir / "config.json").read_text())["type"] == "memoryvla"
    if schema != "libero":
        return  # resuming reads the checkpoint, not the dataset's schema: once is enough
    result = run(
        str(BIN / "lerobot-train"),
        f"--config_path={model_dir / 'train_config.json'}",
        "--resume=true",
        "--steps=5",
    )
    assert "Resuming" in result.stdout + result.stderr
    assert (out / "checkpoints" / "000005" / "pretrained_model" / "model.safetensors").exists()
    # the policy's schedule is lerobot-train's, saved with the run and resumed where it stopped
    train_config = json.loads((model_dir / "train_config.json").read_text())
    assert train_config["scheduler"] == {"type": "cosine_annealing_with_warmup", "num_warmup_steps": 2}
    state = out / "checkpoints" / "000005" / "training_state" / "scheduler_state.json"
    assert json.loads(state.read_text())["last_epoch"] == 5


@pytest.mark.slow
def test_lerobot_eval_runs_a_trained_checkpoint_on_pusht(tmp_path):
    write_dataset(tmp_path / "data", "pusht", episodes=2, length=10)
    out = tmp_path / "train"
    run(
        str(BIN / "lerobot-train"),
        *TINY_TRAIN,
        "--dataset.repo_id=local/pusht",
        f"--dataset.root={tmp_path / 'data'}",
        "--steps=2",
        "--save_freq=2",
        f"--output_dir={out}",
    )
    eval_dir = tmp_path / "eval"
    run(
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint(out)}",
        "--policy.device=cpu",
        "--env.type=pusht",
        "--env.episode_length=40",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--eval.use_async_envs=false",
        f"--output_dir={eval_dir}",
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    assert len(info["per_task"][0]["metrics"]["successes"]) == 2
