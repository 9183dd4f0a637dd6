"""MemoryVLAConfig: presets, validation, history-window delta indices, paper-size parameter counts."""

import inspect
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from lerobot.configs.policies import PreTrainedConfig

from helpers import BIN, make_config, write_dataset
from lerobot_policy_memoryvla import MemoryVLAConfig
from lerobot_policy_memoryvla.presets import PRESETS
from lerobot_policy_memoryvla.summary import summarize
from lerobot_policy_memoryvla.training_window import chunk_index_table


def test_defaults_follow_the_paper():
    config = MemoryVLAConfig(device="cpu")
    assert config.preset == "paper" and config.type == "memoryvla"
    assert (config.chunk_size, config.n_action_steps, config.memory_length) == (16, 8, 16)
    assert (config.num_inference_steps, config.cfg_scale, config.repeated_diffusion_steps) == (10, 1.5, 4)
    assert (config.dit_hidden_size, config.dit_depth, config.dit_num_heads) == (1024, 24, 16)
    assert config.cognitive_dim == 4096 and config.perceptual_dim == 256
    assert config.memory_stride == 8  # one window entry per model call
    optimizer = config.get_optimizer_preset()
    assert (optimizer.lr, optimizer.weight_decay, optimizer.grad_clip_norm) == (2e-5, 0.0, 1.0)
    assert config.get_scheduler_preset() is None
    assert config.push_to_hub is False


def test_every_field_says_where_it_comes_from():
    """Each field MemoryVLAConfig declares has a comment of its own right above it (draccus shows it as the
    field's --help) that opens with its origin; the groups have headers, as LeRobot's ACT and pi05 do."""
    source = inspect.getsource(MemoryVLAConfig).splitlines()
    own = MemoryVLAConfig.__annotations__
    untagged, headers = [], [line for line in source if line.strip().startswith("# --- ")]
    for i, line in enumerate(source):
        match = re.match(r"    (\w+): ", line)
        if not match or match.group(1) not in own:
            continue
        j = i - 1
        while (
            j > 0 and source[j - 1].strip().startswith("#") and not source[j - 1].strip().startswith("# ---")
        ):
            j -= 1  # to the first line of the comment block above the field
        if not source[i - 1].strip().startswith("#") or not re.match(
            r"\s*# \[(paper|authors|LeRobot|ours)\]", source[j]
        ):
            untagged.append(match.group(1))
    assert len(own) > 60 and untagged == []
    assert len(headers) >= 8


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_presets_fill_only_unset_fields(preset):
    config = MemoryVLAConfig(preset=preset, device="cpu", dit_depth=3)
    assert config.dit_depth == 3
    for name, value in PRESETS[preset].items():
        if name != "dit_depth":
            assert getattr(config, name) == value


def test_saved_config_round_trips(tmp_path):
    config = make_config(memory_type="perceptual", memory_consolidation="fifo")
    config.save_pretrained(tmp_path)
    loaded = PreTrainedConfig.from_pretrained(tmp_path)
    assert isinstance(loaded, MemoryVLAConfig)
    for name in ("memory_type", "memory_consolidation", "llm_config", "dino_kwargs", "memory_window", "fps"):
        assert getattr(loaded, name) == getattr(config, name)
    assert json.loads((tmp_path / "config.json").read_text())["type"] == "memoryvla"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"memory_type": "episodic"}, "memory_type"),
        ({"memory_fusion": "concat"}, "memory_fusion"),
        ({"memory_consolidation": "lru"}, "memory_consolidation"),
        ({"memory_write": "both"}, "memory_write"),
        ({"loss_frames": "some"}, "loss_frames"),
        ({"preset": "huge"}, "preset"),
        ({"memory_length": 0}, "memory_length"),
        ({"n_action_steps": 20}, "n_action_steps"),
        ({"cfg_dropout": 1.0}, "cfg_dropout"),
        ({"dit_num_heads": 3}, "dit_hidden_size"),
        ({"memory_num_heads": 3}, "memory_num_heads"),
        ({"memory_stride": 0}, "memory_stride"),
        ({"scheduler": "linear"}, "scheduler"),
        ({"scheduler_warmup_steps": -1}, "scheduler_warmup_steps"),
        ({"llm_config": {"hidden_size": 8}}, "model_type"),
    ],
)
def test_invalid_values_name_the_field(overrides, message):
    with pytest.raises(ValueError, match=message):
        MemoryVLAConfig(**{"preset": "tiny", "device": "cpu", **overrides})


def test_the_cosine_schedule_warms_up_then_decays_every_group_to_zero_at_the_last_step():
    import torch

    config = MemoryVLAConfig(preset="tiny", device="cpu", scheduler="cosine", scheduler_warmup_steps=10)
    groups = [{"params": [torch.nn.Parameter(torch.zeros(1))], "lr": lr} for lr in (1e-3, 1e-4)]
    optimizer = torch.optim.AdamW(groups)
    scheduler = config.get_scheduler_preset().build(optimizer, num_training_steps=110)
    lrs = []
    for _ in range(111):
        lrs.append([group["lr"] for group in optimizer.param_groups])
        optimizer.step()
        scheduler.step()
    assert lrs[0] == [0.0, 0.0] and lrs[5] == pytest.approx([5e-4, 5e-5])  # the linear warm-up
    assert lrs[10] == pytest.approx([1e-3, 1e-4])  # the peak, each group at its own lr
    assert lrs[60] == pytest.approx([5e-4, 5e-5])  # half-way down the cosine
    assert lrs[110] == pytest.approx([0.0, 0.0], abs=1e-12)


def test_feature_validation():
    config = make_config(image_key="observation.images.wrist")
    with pytest.raises(ValueError, match="observation.images.wrist"):
        config.validate_features()
    config = make_config(action_dim=2, gripper_index=6)
    with pytest.raises(ValueError, match="gripper_index"):
        config.validate_features()


def test_history_window_delta_indices():
    config = make_config(memory_window=4, n_action_steps=3, chunk_size=5)
    assert config.memory_stride == 3
    assert config.observation_delta_indices == [-9, -6, -3, 0]
    # Every window frame's chunk is loaded; overlapping chunks share actions.
    assert config.action_delta_indices == list(range(-9, 5))
    table = chunk_index_table(config)
    for offset, row in zip(config.window_offsets, table, strict=True):
        assert [config.action_delta_indices[i] for i in row] == list(range(offset, offset + 5))
    last = make_config(memory_window=4, n_action_steps=3, chunk_size=5, loss_frames="last")
    assert last.action_delta_indices == list(range(5))
    sparse = make_config(memory_window=2, memory_stride=10, chunk_size=4, n_action_steps=2)
    assert sparse.action_delta_indices == [-10, -9, -8, -7, 0, 1, 2, 3]
    assert make_config(action_ensemble=True, ensemble_horizon=2).memory_stride == 1


def test_llm_architecture_is_read_from_a_local_model(tmp_path):
    from transformers import AutoConfig

    qwen = dict(
        hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, vocab_size=300
    )
    AutoConfig.for_model(model_type="qwen2", **qwen).save_pretrained(tmp_path)
    config = MemoryVLAConfig(preset="tiny", device="cpu", llm_name_or_path=str(tmp_path))
    assert config.llm_config["model_type"] == "qwen2" and config.cognitive_dim == 32
    assert config.tokenizer_name_or_path == str(tmp_path)


# Reference sizes of the authors' checkpoint (its published per-module parameter counts).
PAPER_COUNTS = {
    "se_compression": 1.28e6,
    "cognitive_memory": 423.7e6,
    "perceptual_memory": 1.66e6,
    "action_expert": 408.8e6,
    "projector": 71.4e6,
}


def test_paper_preset_matches_the_original_parameter_counts():
    counts = summarize("paper")
    for name, expected in PAPER_COUNTS.items():
        assert abs(counts[name] - expected) / expected < 0.005, (name, counts[name])
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")
    assert 8.1e9 < counts["total"] < 8.4e9


def test_summary_cli_json():
    command = [sys.executable, "-m", "lerobot_policy_memoryvla.summary", "--preset", "paper", "--json"]
    out = subprocess.run(command, capture_output=True, text=True, check=True)
    counts = json.loads(out.stdout)["parameters"]
    assert set(counts) == {"total", *PAPER_COUNTS, "dino", "siglip", "llm"}
    assert abs(counts["action_expert"] - 408.8e6) / 408.8e6 < 0.005


def test_no_memory_summary_has_no_memory_parameters():
    counts = summarize("tiny", memory_type="none")
    assert counts["cognitive_memory"] == counts["perceptual_memory"] == 0


# The datasets the shipped configs name, as published: camera, action size, and how many dataset frames one
# control step of the env they are evaluated in is (one memory entry is one model call, counted in dataset
# frames). IPEC's LIBERO conversions keep OpenVLA's no-noops RLDS data: one frame per 20 Hz control step, the
# agentview camera as observation.images.image, state 8, action 7 with the RLDS gripper (0 closed, 1 open).
# lerobot/libero too holds one frame per 20 Hz step (its 273,465 frames are the four no-noops sets'), though
# its metadata says fps 10: the fps field is a label, not what the stride counts.
DATASETS = {
    "IPEC-COMMUNITY/libero_spatial_no_noops_1.0.0_lerobot": {
        "camera": "observation.images.image",
        "action": 7,
        "frames_per_env_step": 1,
    },
    "IPEC-COMMUNITY/libero_object_no_noops_1.0.0_lerobot": {
        "camera": "observation.images.image",
        "action": 7,
        "frames_per_env_step": 1,
    },
    "IPEC-COMMUNITY/libero_goal_no_noops_1.0.0_lerobot": {
        "camera": "observation.images.image",
        "action": 7,
        "frames_per_env_step": 1,
    },
    "local/libero_10_90_no_noops": {
        "camera": "observation.images.image",
        "action": 7,
        "frames_per_env_step": 1,
    },
    "lerobot/libero": {
        "camera": "observation.images.image",
        "action": 7,
        "frames_per_env_step": 1,
        "fps": 10,
    },
    "IPEC-COMMUNITY/bridge_orig_lerobot": {
        "camera": "observation.images.image_0",
        "action": 7,
        "frames_per_env_step": 1,
    },
    "local/memory_suite_shellgame": {"camera": "observation.image", "action": 7, "frames_per_env_step": 1},
}
ENV_CONTROL_HZ = {"libero": 20, "bridge": 5, "memory_suite": 10}  # LeRobot's LIBERO env, WidowX, the suite
ROOT = Path(__file__).parents[1]
PAPER_RECIPES = {"libero_spatial": 20_000, "libero_object": 20_000, "libero_goal": 20_000, "libero_10_90": 40_000,
                 "bridge": 50_000}  # fmt: skip


@pytest.mark.slow
def test_a_libero_recipe_on_a_v2_1_dataset_stops_with_the_conversion_command(tmp_path):
    """IPEC's LIBERO sets are in an older LeRobot format: lerobot-train with our recipe stops before anything
    runs, naming the conversion docs/reproducing_the_paper.md gives (LeRobot's own message, which it relies on)."""
    write_dataset(tmp_path / "data", "libero", episodes=1, length=4)
    info_file = tmp_path / "data" / "meta" / "info.json"
    info = json.loads(info_file.read_text())
    info_file.write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    args = [str(BIN / "lerobot-train"), f"--config_path={ROOT / 'configs' / 'libero_spatial.json'}"]
    args += [f"--dataset.root={tmp_path / 'data'}", "--policy.device=cpu", f"--output_dir={tmp_path / 'out'}"]
    result = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert result.returncode != 0
    command = "convert_dataset_v21_to_v30 --repo-id=IPEC-COMMUNITY/libero_spatial_no_noops_1.0.0_lerobot"
    assert command in result.stderr
    assert command.split(" --")[0] in (ROOT / "docs" / "reproducing_the_paper.md").read_text()


def test_the_docs_stride_lerobot_libero_by_its_frames_not_its_fps_label():
    """The advice for training on lerobot/libero (docs/reproducing_the_paper.md): 8 actions per call are 8
    dataset frames."""
    readme = (ROOT / "docs" / "reproducing_the_paper.md").read_text()
    lines = readme.splitlines()
    advice = next(line for line in lines if "--dataset.repo_id=lerobot/libero" in line and "stride" in line)
    stride = int(re.search(r"--policy\.memory_stride=(\d+)", advice).group(1))
    assert stride == 8 * DATASETS["lerobot/libero"]["frames_per_env_step"]
    assert stride != 8 * DATASETS["lerobot/libero"]["fps"] / ENV_CONTROL_HZ["libero"]  # not the label's 4


@pytest.mark.parametrize(
    "path", sorted((Path(__file__).parents[1] / "configs").glob("*.json")), ids=lambda p: p.stem
)
def test_shipped_train_configs_parse_and_fit_their_dataset(path):
    from lerobot.configs.train import TrainPipelineConfig

    config = TrainPipelineConfig.from_pretrained(path, cli_args=["--policy.device=cpu"])
    policy = config.policy
    assert isinstance(policy, MemoryVLAConfig) and policy.push_to_hub is False
    dataset = DATASETS[config.dataset.repo_id]
    assert policy.image_key == dataset["camera"]
    assert policy.gripper_index is None or policy.gripper_index < dataset["action"]
    # One memory entry = one model call at inference, counted in dataset frames.
    env = next(name for name in ENV_CONTROL_HZ if path.stem.startswith(name))
    env_steps_per_call = 1 if policy.action_ensemble else policy.n_action_steps
    assert policy.memory_stride == env_steps_per_call * dataset["frames_per_env_step"]
    if path.stem in PAPER_RECIPES:  # the paper's hyperparameters
        assert config.steps == PAPER_RECIPES[path.stem] and policy.preset == "paper"
        assert config.batch_size * policy.memory_window * 8 == 256  # global batch on 8 GPUs, in frames
        assert (policy.optimizer_lr, policy.memory_length, policy.chunk_size) == (2e-5, 16, 16)
        assert (policy.num_inference_steps, policy.cfg_scale) == (10, 1.5)
        # The paper's starting points: OpenVLA-7B for LIBERO, CogACT-Large (VLM and DiT) for Bridge.
        expected = "checkpoints/cogact-large" if env == "bridge" else "checkpoints/openvla-7b-prismatic"
        assert policy.pretrained_vlm == expected
        assert policy.pretrained_action_expert == (expected if env == "bridge" else None)
    if env == "libero":  # the no-noops data keeps the RLDS gripper; LeRobot's env opens at -1
        assert policy.gripper_env_values == (1.0, -1.0) and not policy.action_ensemble
        # The authors' group loader draws whole trajectories (every episode weighs the same); the paper
        # validates every 1k steps and reports the best.
        assert policy.loss_weighting == "episodes" and config.save_freq == 1000
    if env == "bridge":
        assert policy.action_ensemble and (policy.ensemble_horizon, policy.ensemble_alpha) == (7, 0.1)
        assert policy.loss_weighting == "frames"  # the authors' stream loader: every frame once per epoch
