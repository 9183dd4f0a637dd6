"""Test helpers: tiny MemoryVLA configs/policies, synthetic batches and local LeRobotDatasets.

Nothing here downloads anything: backbones are random-init timm models, the LLM is a tiny LLaMA, the
tokenizer is the built-in byte-level one, and datasets are written to tmp directories.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from lerobot_policy_memoryvla import MemoryVLAConfig, MemoryVLAPolicy, make_memoryvla_pre_post_processors
from lerobot_policy_memoryvla.envs.recording import scheduling_kept

IMAGE_KEY = "observation.image"

# Dataset schemas of the benchmarks we target: camera key, image size, state and action sizes, fps.
SCHEMAS = {
    "libero": {"camera": "observation.images.image", "size": 256, "state": 8, "action": 7, "fps": 10},
    "bridge": {"camera": "observation.images.image_0", "size": 256, "state": 8, "action": 7, "fps": 5},
    "pusht": {"camera": "observation.image", "size": 96, "state": 2, "action": 2, "fps": 10},
}


def make_config(action_dim: int = 7, image_size: int = 64, **overrides) -> MemoryVLAConfig:
    """A tiny-preset config with one camera and a `action_dim` action."""
    overrides.setdefault("memory_window", 4)
    overrides.setdefault("memory_length", 4)
    # The synthetic batches below hold the window's frames only; a test that wants the burn-in (by default
    # memory_length frames, see test_configuration) asks for it.
    overrides.setdefault("memory_burn_in", 0)
    overrides.setdefault("n_action_steps", 4)
    overrides.setdefault("chunk_size", 8)
    overrides.setdefault("num_inference_steps", 3)
    return MemoryVLAConfig.for_camera(
        IMAGE_KEY, action_dim, image_size, preset="tiny", device="cpu", fps=10.0, **overrides
    )


def make_policy(seed: int = 0, untrained_output: bool = False, **overrides) -> MemoryVLAPolicy:
    """A tiny policy. Its DiT output layers (zero at init, which makes every action equal) get small
    random weights unless `untrained_output`, so that actions depend on the observations and memory."""
    torch.manual_seed(seed)
    policy = MemoryVLAPolicy(make_config(**overrides), load_pretrained_weights=False)
    if not untrained_output:
        net = policy.model.action_expert.net
        zero_init = [net.final_layer.linear] + [
            b.perception_attention.out_proj for b in net.blocks if b.perception_attention is not None
        ]
        with torch.no_grad():
            for layer in zero_init:
                layer.weight.normal_(std=0.1)
                layer.bias.normal_(std=0.1)
    return policy


def observation_batch(
    config: MemoryVLAConfig, batch_size: int = 2, seed: int = 0, tasks: list[str] | None = None
):
    """A raw (unprocessed) inference observation, as lerobot-eval hands it to the preprocessor."""
    g = torch.Generator().manual_seed(seed)
    size = config.input_features[IMAGE_KEY].shape[-1]
    return {
        IMAGE_KEY: torch.rand(batch_size, 3, size, size, generator=g),
        "task": tasks or [f"pick up block {i}" for i in range(batch_size)],
    }


def training_batch(config: MemoryVLAConfig, batch_size: int = 2, seed: int = 0, pad_frames: int = 0):
    """A raw training batch with a history window, as lerobot-train hands it to the preprocessor."""
    g = torch.Generator().manual_seed(seed)
    size = config.input_features[IMAGE_KEY].shape[-1]
    W, A = config.memory_window, config.action_dim
    n_actions = len(config.action_delta_indices)
    pad = torch.zeros(batch_size, W, dtype=torch.bool)
    pad[:, :pad_frames] = True
    return {
        IMAGE_KEY: torch.rand(batch_size, W, 3, size, size, generator=g),
        f"{IMAGE_KEY}_is_pad": pad,
        "action": torch.rand(batch_size, n_actions, A, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(batch_size, n_actions, dtype=torch.bool),
        "timestamp": torch.full((batch_size,), 3.0),
        "task": [f"task {i}" for i in range(batch_size)],
    }


def action_stats(action_dim: int) -> dict:
    return {
        "action": {
            "min": -np.ones(action_dim),
            "max": np.ones(action_dim),
            "mean": np.zeros(action_dim),
            "std": np.ones(action_dim),
            "q01": -np.ones(action_dim),
            "q99": np.ones(action_dim),
        }
    }


def processors(config: MemoryVLAConfig, stats: dict | None = None):
    return make_memoryvla_pre_post_processors(config, stats or action_stats(config.action_dim))


def write_dataset(
    root: Path,
    schema: str = "libero",
    episodes: int = 2,
    length: int = 12,
    seed: int = 0,
    use_videos: bool = True,
    action_fn=None,
):
    """A LeRobotDataset with the camera/state/action layout of `schema` and random content
    (`action_fn(episode, rng)` gives the actions instead when set)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    spec = SCHEMAS[schema]
    size = spec["size"]
    camera = {
        "dtype": "video" if use_videos else "image",
        "shape": (size, size, 3),
        "names": ["height", "width", "channels"],
    }
    features = {
        spec["camera"]: camera,
        "observation.state": {"dtype": "float32", "shape": (spec["state"],), "names": None},
        "action": {"dtype": "float32", "shape": (spec["action"],), "names": None},
    }
    dataset = LeRobotDataset.create(
        f"local/{schema}", fps=spec["fps"], features=features, root=root, use_videos=use_videos
    )
    rng = np.random.default_rng(seed)
    for episode in range(episodes):
        for _ in range(length):
            action = rng.uniform(-1, 1, spec["action"]).astype(np.float32)
            if action_fn is not None:
                action = np.asarray(action_fn(episode, rng), dtype=np.float32)
            elif spec["action"] == 7:
                action[6] = float(rng.random() > 0.5)  # a binary gripper
            dataset.add_frame(
                {
                    spec["camera"]: rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                    "observation.state": rng.standard_normal(spec["state"]).astype(np.float32),
                    "action": action,
                    "task": f"Put the block in bowl {episode}",
                }
            )
        with scheduling_kept():  # else the AV1 encoder leaves pytest, and the trainings it starts, real-time
            dataset.save_episode()
    with scheduling_kept():
        dataset.finalize()
    return dataset


def prepared(policy, raw):
    pre, _ = processors(policy.config)
    return pre(raw)


def noise_for(policy, batch_size, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch_size, policy.config.chunk_size, policy.config.action_dim, generator=g)


def window_noise(policy, batch_size, supervised, seed=0):
    """Fixed ``ActionExpert.loss`` draws for ``batch_size`` windows of ``supervised`` supervised frames."""
    g = torch.Generator().manual_seed(seed)
    R, T, A = policy.config.repeated_diffusion_steps, policy.config.chunk_size, policy.config.action_dim
    return {
        "noise": torch.randn(R, batch_size * supervised, T, A, generator=g),
        "timesteps": torch.randint(0, 100, (R, batch_size * supervised), generator=g),
        "drop": torch.zeros(R, batch_size * supervised, dtype=torch.bool),
    }


def rollout(policy, frames, seed=0):
    """Actions of select_action over `frames` (list of prepared batches), with fixed per-call noise."""
    actions, calls = [], 0
    with torch.inference_mode():
        for batch in frames:
            empty = policy.rollout is None or bool(
                (policy.rollout.queue_pos >= policy.config.n_action_steps).all()
            )
            noise = noise_for(policy, batch[IMAGE_KEY].shape[0], seed + calls) if empty else None
            calls += int(empty)
            actions.append(policy.select_action(batch, noise=noise))
    return torch.stack(actions, 1)


def episode(policy, steps, batch_size=2, seed=0):
    return [
        prepared(policy, observation_batch(policy.config, batch_size, seed=seed + t)) for t in range(steps)
    ]


# The LeRobot CLIs -----------------------------------------------------------------------------------------

BIN = Path(sys.executable).parent
TINY_TRAIN = [
    "--policy.type=memoryvla",
    "--policy.preset=tiny",
    "--policy.device=cpu",
    "--policy.memory_window=3",
    "--policy.n_action_steps=4",
    "--policy.chunk_size=8",
    "--batch_size=2",
    "--num_workers=0",
    "--log_freq=1",
    "--wandb.enable=false",
]


def run(*args: str, timeout: int = 600, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    result = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)
    assert result.returncode == 0, (
        f"{' '.join(args)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-6000:]}"
    )
    return result


def checkpoint(output_dir: Path, step: str = "last") -> Path:
    return output_dir / "checkpoints" / step / "pretrained_model"
