"""Training under Accelerate: several CPU processes (DDP over gloo) through the committed launcher config,
FSDP on two CPU ranks through the committed FSDP config, FSDP units and RAM-efficient construction (checked
on the meta device and with the launcher's env vars)."""

import json
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file

from helpers import (
    BIN,
    IMAGE_KEY,
    TINY_TRAIN,
    checkpoint,
    make_config,
    make_policy,
    prepared,
    run,
    training_batch,
)
from lerobot_policy_memoryvla import MemoryVLAConfig, MemoryVLAPolicy
from lerobot_policy_memoryvla.distributed import fsdp_unit_classes, fsdp_units
from lerobot_policy_memoryvla.envs import MemorySuiteEnv, record

ROOT = Path(__file__).resolve().parents[1]
ACCELERATE = ROOT / "configs" / "accelerate"


@pytest.mark.slow
def test_two_cpu_processes_train_as_one_job_with_identical_weights(tmp_path):
    record(MemorySuiteEnv(task="ShellGame"), 3, tmp_path / "data", repo_id="local/data", progress=False)
    output = tmp_path / "train"
    result = run(
        str(BIN / "accelerate"),
        "launch",
        f"--config_file={ACCELERATE / 'cpu_2_processes.yaml'}",
        str(ROOT / "tests" / "distributed_train.py"),
        *TINY_TRAIN,
        "--policy.memory_burn_in=2",
        "--policy.gripper_index=6",
        "--dataset.repo_id=local/data",
        f"--dataset.root={tmp_path / 'data'}",
        f"--output_dir={output}",
        "--steps=3",
        "--save_freq=3",
    )
    log = result.stdout + result.stderr
    assert "Effective batch size: 2 x 2 = 4" in log, log[-3000:]
    ranks = [load_file(output / f"rank{i}.safetensors") for i in range(2)]
    assert ranks[0].keys() == ranks[1].keys()
    for key, tensor in ranks[0].items():
        assert torch.equal(tensor, ranks[1][key]), key  # DDP kept the replicas in step
    # The checkpoint (saved by rank 0) holds those weights and evaluates in the env.
    policy = MemoryVLAPolicy.from_pretrained(checkpoint(output))
    for key, tensor in policy.state_dict().items():
        assert torch.equal(tensor, ranks[0][key]), key
    run(
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint(output)}",
        "--policy.device=cpu",
        "--env.type=memory_suite",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        f"--output_dir={tmp_path / 'eval'}",
    )
    assert (tmp_path / "eval" / "eval_info.json").exists()


# Every memory path through the wrapped modules, in one launch (each launch costs two process starts).
FSDP_VARIANTS = {
    "windows read at once": {"memory_burn_in": 0},
    "burn-in": {"memory_burn_in": 2},  # then the scan
    "no memory": {"memory_type": "none"},  # no memory streams at all
}


@pytest.mark.slow
def test_fsdp_trains_with_every_memory_path_and_keeps_buffers_and_reductions_in_fp32(tmp_path):
    """Two gloo ranks wrapped by FSDP with the committed config (tests/fsdp_train.py does what Accelerate
    does on GPUs): every memory path runs through the wrapped modules' forwards, the config's wrap classes
    exist with every memory type, and bf16 FSDP keeps LLaMA's rotary frequencies and the gradient
    reduction in fp32."""
    run(
        str(BIN / "accelerate"),
        "launch",
        f"--config_file={ACCELERATE / 'fsdp_8gpu.yaml'}",
        "--num_processes=2",
        "--fsdp_sync_module_states=false",  # Accelerate allows it only on GPUs
        "--fsdp_cpu_ram_efficient_loading=false",
        str(ROOT / "tests" / "fsdp_train.py"),
        str(tmp_path),
        json.dumps(FSDP_VARIANTS),
    )
    ranks = [json.loads((tmp_path / f"rank{i}.json").read_text()) for i in range(2)]
    for variant in FSDP_VARIANTS:
        for rank in ranks:
            result = rank[variant]
            assert all(torch.isfinite(torch.tensor(result["losses"]))), variant
            assert (
                "param_dtype=torch.bfloat16, reduce_dtype=torch.float32, buffer_dtype=torch.float32"
                in result["mixed_precision"]
            ), variant
            assert result["llm_buffers"]["rotary_emb.inv_freq"] == "torch.float32", variant
        assert ranks[0][variant]["losses"] == ranks[1][variant]["losses"], variant  # same weights and batch


def test_the_loss_depends_on_the_batch_not_on_how_it_is_split():
    """Each rank averages its own samples and DDP averages the ranks: the same as one process's mean."""
    policy = make_policy(memory_burn_in=2, augment_images=False).eval()
    config = policy.config
    raw = training_batch(make_config(memory_window=config.memory_window + 2), batch_size=4)
    batch = prepared(policy, raw)
    R, T, A = config.repeated_diffusion_steps, config.chunk_size, config.action_dim
    g = torch.Generator().manual_seed(0)
    W = config.memory_window
    draws = {
        "noise": torch.randn(R, 4, W, T, A, generator=g),
        "timesteps": torch.randint(0, 100, (R, 4, W), generator=g),
        "drop": torch.zeros(R, 4, W, dtype=torch.bool),
    }

    def rows(b, sl):
        return {k: v[sl] if isinstance(v, torch.Tensor | list) and len(v) == 4 else v for k, v in b.items()}

    policy.set_episodes([0, 1], [0, 50], [50, 30])  # with the loss weights of the dataset's episodes
    batch["episode_index"] = torch.tensor([0, 1, 0, 1])
    batch["index"] = torch.tensor([10, 55, 49, 79])

    whole = policy.forward(batch, **{k: v.flatten(1, 2) for k, v in draws.items()})[0]
    halves = [
        policy.forward(rows(batch, sl), **{k: v[:, sl].flatten(1, 2) for k, v in draws.items()})[0]
        for sl in (slice(0, 2), slice(2, 4))
    ]
    torch.testing.assert_close(whole, torch.stack(halves).mean(), rtol=1e-5, atol=1e-6)


def wrap_classes(name: str) -> list[str]:
    config = yaml.safe_load((ACCELERATE / name).read_text())
    return sorted(config["fsdp_config"]["fsdp_transformer_layer_cls_to_wrap"].split(","))


def meta_policy(preset: str) -> MemoryVLAPolicy:
    config = MemoryVLAConfig.for_camera(
        IMAGE_KEY,
        image_size=224,
        preset=preset,
        dino_weights=None,
        siglip_weights=None,
        llm_name_or_path=None,
    )
    with torch.device("meta"):
        policy = MemoryVLAPolicy(config, load_pretrained_weights=False)
    assert all(p.is_meta for p in policy.parameters())  # nothing allocated for the 8B parameters
    return policy


def test_fsdp_units_of_the_paper_preset():
    policy = meta_policy("paper")
    classes = fsdp_unit_classes(policy)
    assert classes == ["Block", "DiTBlock", "LlamaDecoderLayer", "PerceptualCognitiveMemory"]
    for name in ("fsdp_8gpu.yaml", "fsdp_multi_node.yaml"):
        assert wrap_classes(name) == classes, name
    units = fsdp_units(policy)
    assert units["DiTBlock"]["units"] == 24
    assert units["LlamaDecoderLayer"]["units"] == 32
    assert units["Block"]["units"] == 23 + 26  # DINOv2 ViT-L and SigLIP SO400M, each without its last block
    assert units["PerceptualCognitiveMemory"]["units"] == 1  # both streams
    total = sum(p.numel() for p in policy.parameters())
    assert sum(u["parameters"] for u in units.values()) == total
    per_layer = units["LlamaDecoderLayer"]["parameters"] / 32
    assert abs(per_layer - 202.4e6) / 202.4e6 < 0.01  # 4 x 4096^2 + 3 x 4096 x 11008 + norms
    # The root unit (token embedding, projector, SE bottleneck, memory streams, DiT embedders) stays below
    # a tenth of the model: no single unit has to gather much more than a decoder layer's worth at once.
    assert units["root"]["parameters"] < 0.1 * total


def test_fsdp_units_of_the_small_preset_use_the_same_class_names():
    assert fsdp_unit_classes(meta_policy("small")) == wrap_classes("fsdp_8gpu.yaml")


def test_the_ddp_config_names_only_presets_whose_training_state_fits_one_80gb_gpu():
    """DDP keeps fp32 weights, gradients and both AdamW moments (16 bytes per parameter) on every GPU."""
    header = (ACCELERATE / "ddp_8gpu.yaml").read_text()
    presets = next(line for line in header.splitlines() if line.startswith("# presets:"))
    named = [name.strip() for name in presets.split(":", 1)[1].split(",")]
    assert "paper" not in named and "small" in named
    for preset in named:
        parameters = sum(p.numel() for p in meta_policy(preset).parameters())
        assert 16 * parameters < 80e9, (preset, parameters)
    assert 16 * sum(p.numel() for p in meta_policy("paper").parameters()) > 80e9


def test_ranks_that_get_weights_from_rank_0_read_none(tmp_path, monkeypatch):
    source = make_policy(seed=3)
    source.save_pretrained(tmp_path)
    monkeypatch.setenv("ACCELERATE_USE_FSDP", "true")
    monkeypatch.setenv("FSDP_CPU_RAM_EFFICIENT_LOADING", "true")
    monkeypatch.setenv("LOCAL_RANK", "1")
    other = MemoryVLAPolicy.from_pretrained(tmp_path, config=source.config)
    params = dict(other.named_parameters())
    assert all(p.device.type == "cpu" for p in params.values())
    saved = dict(source.named_parameters())
    assert not torch.equal(params[next(iter(params))], saved[next(iter(saved))])  # placeholders, not read
    assert all(p.requires_grad == saved[k].requires_grad for k, p in params.items())
    # Buffers are computed, not loaded: every rank has the right ones before FSDP syncs the parameters.
    for key, buffer in source.model.named_buffers():
        torch.testing.assert_close(dict(other.model.named_buffers())[key], buffer)
    monkeypatch.setenv("LOCAL_RANK", "0")
    rank0 = MemoryVLAPolicy.from_pretrained(tmp_path, config=source.config)
    for key, tensor in source.state_dict().items():
        assert torch.equal(rank0.state_dict()[key], tensor), key
