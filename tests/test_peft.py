"""LoRA through LeRobot's PEFT integration (``lerobot-train --peft.*``): the policy's default targets, the
wrapped policy's memory API, its adapter saved, pushed and loaded back by ``make_policy``."""

import json

import torch
from lerobot.configs.default import DatasetConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.factory import make_policy
from test_hub import REPO, FakeHfApi, fake_hub  # noqa: F401 (the fixture)

from helpers import episode, make_config, prepared, training_batch
from helpers import make_policy as tiny_policy
from lerobot_policy_memoryvla.envs import MemorySuiteEnv
from lerobot_policy_memoryvla.probe import MemoryProbe


def wrapped(tmp_path, r: int = 4):
    """A tiny policy saved as the base checkpoint, then wrapped as lerobot-train wraps it for --peft."""
    base = tiny_policy(augment_images=False)
    base.save_pretrained(tmp_path / "base")
    base.config.pretrained_path = tmp_path / "base"
    return base, base.wrap_with_peft(peft_cli_overrides={"method_type": "LORA", "r": r})


def test_lora_adapts_the_vlms_attention_and_trains_the_new_modules_in_full(tmp_path):
    base, policy = wrapped(tmp_path)
    trainable = {name for name, p in policy.named_parameters() if p.requires_grad}
    lora = {name.split(".lora_")[0] for name in trainable if ".lora_" in name}
    layers, blocks = 2, 2  # the tiny LLaMA's layers, each tiny ViT's blocks
    assert len(lora) == layers * 4 + 2 * blocks * 2  # q/k/v/o of the LLM, qkv/proj of both ViTs
    assert all(".self_attn." in name or ".attn." in name for name in lora)
    fully = {"perceptual_compression", "projector", "memory", "action_expert"}
    for part in fully:
        copy = [n for n in trainable if f"{part}.modules_to_save.default." in n]
        assert copy, part  # every parameter of the module's trainable copy
        module = dict(policy.named_modules())[next(n for n, _ in policy.named_modules() if n.endswith(part))]
        assert all(p.requires_grad for p in module.modules_to_save.default.parameters())
    frozen = [n for n, p in policy.named_parameters() if ".mlp." in n and "llm" in n]
    assert frozen and not any(n in trainable for n in frozen)  # the LLM's MLPs stay as pretrained
    assert policy.config.use_peft


def test_the_wrapped_policy_keeps_its_memory_api_and_trains(tmp_path):
    _, policy = wrapped(tmp_path)
    policy.eval()
    frames = episode(policy, 5)
    with torch.inference_mode(), MemoryProbe(policy) as probe:
        for frame in frames:
            action = policy.select_action(frame)
    assert action.shape == (2, 7) and len(probe.calls) == 2  # a call every 4 steps, read by the inspector
    assert policy.rollout.calls.tolist() == [2, 2]
    policy.reset(env_ids=[1])  # per-row reset through the PEFT wrapper
    assert policy.rollout.calls.tolist() == [2, 0]
    state = policy.episode_state()
    assert state["calls"].tolist() == [2, 0] and "perceptual.entries" in state
    policy.reset()
    assert policy.rollout is None
    policy.train()
    config = make_config(augment_images=False)
    loss, _ = policy(prepared(policy, training_batch(config, batch_size=2)))
    loss.backward()
    grads = {n: p.grad for n, p in policy.named_parameters() if p.requires_grad}
    assert any(g is not None and g.abs().sum() > 0 for n, g in grads.items() if "lora_B" in n)
    assert any(g is not None and g.abs().sum() > 0 for n, g in grads.items() if "action_expert" in n)


def test_the_adapter_is_pushed_and_loads_back_with_its_memory(tmp_path, fake_hub):  # noqa: F811
    base, policy = wrapped(tmp_path)
    base.config.repo_id = REPO
    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id="local/data"), policy=base.config, output_dir=tmp_path / "run", steps=2
    )
    base.push_model_to_hub(cfg, peft_model=policy)  # what lerobot-train does with --policy.push_to_hub
    files = {name for upload in FakeHfApi.uploads for name in upload["files"]}
    assert {"adapter_model.safetensors", "adapter_config.json", "config.json", "README.md"} <= files
    policy.save_pretrained(tmp_path / "adapter")  # lerobot-train's checkpoint of a PEFT run
    base.config.save_pretrained(tmp_path / "adapter")
    adapter_config = json.loads((tmp_path / "adapter" / "adapter_config.json").read_text())
    assert adapter_config["base_model_name_or_path"] == str(tmp_path / "base")
    config = base.config.__class__.from_pretrained(tmp_path / "adapter")
    assert config.use_peft
    config.pretrained_path = tmp_path / "adapter"
    loaded = make_policy(config, env_cfg=MemorySuiteEnv())
    loaded.eval()
    frames = episode(loaded, 2)
    with torch.inference_mode():
        policy.eval()
        policy.reset()
        noise = torch.zeros(2, 8, 7)
        expected = policy.predict_action_chunk(frames[0], noise=noise)
        torch.testing.assert_close(loaded.predict_action_chunk(frames[0], noise=noise), expected)
    assert loaded.rollout.calls.tolist() == [1, 1]  # the memory works through the loaded adapter
