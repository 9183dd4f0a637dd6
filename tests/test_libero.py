"""LIBERO end to end on the CPU (set up by `make libero`, which `make test` runs first): a tiny checkpoint
trained on a local LIBERO-schema dataset, evaluated by lerobot-eval in LeRobot's LIBERO env, with a look at
exactly what the policy received."""

import json
import os
import sys

import pytest
import torch
import torchvision.transforms.v2.functional as TF
from torchvision.transforms import InterpolationMode

from helpers import BIN, SCHEMAS, TINY_TRAIN, checkpoint, run, write_dataset
from lerobot_policy_memoryvla import MemoryVLAPolicy

os.environ.setdefault("MUJOCO_GL", "egl")  # before MuJoCo is imported: Mesa's EGL renders without a GPU
CAMERA = SCHEMAS["libero"]["camera"]


@pytest.fixture(scope="module")
def libero_checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("libero")
    write_dataset(root / "data", "libero", episodes=2, length=10)
    common = ["--dataset.repo_id=local/libero", f"--dataset.root={root / 'data'}", "--policy.gripper_index=6"]
    run(
        str(BIN / "lerobot-train"),
        *TINY_TRAIN,
        *common,
        "--steps=2",
        "--save_freq=2",
        f"--output_dir={root / 'train'}",
    )
    return checkpoint(root / "train")


@pytest.mark.slow
def test_lerobot_eval_in_libero_sees_one_correctly_oriented_frame_of_the_expected_size(
    libero_checkpoint, tmp_path, monkeypatch
):
    from lerobot.envs.libero import LiberoEnv
    from lerobot.scripts import lerobot_eval

    raw_frames, policy_frames = [], []
    reset = LiberoEnv.reset

    def recording_reset(self, *args, **kwargs):
        observation, info = reset(self, *args, **kwargs)
        raw_frames.append(observation["pixels"]["image"].copy())  # [H, W, 3] uint8 as MuJoCo rendered it
        return observation, info

    select_action = MemoryVLAPolicy.select_action

    def recording_select_action(self, batch, **kwargs):
        policy_frames.append(batch[CAMERA].detach().clone())
        return select_action(self, batch, **kwargs)

    monkeypatch.setattr(LiberoEnv, "reset", recording_reset)
    monkeypatch.setattr(MemoryVLAPolicy, "select_action", recording_select_action)
    output = tmp_path / "eval"
    monkeypatch.setattr(sys, "argv", [
        "lerobot-eval", f"--policy.path={libero_checkpoint}", "--policy.device=cpu", "--env.type=libero",
        "--env.task=libero_spatial", "--env.task_ids=[0]", "--env.episode_length=12",
        "--env.observation_height=256", "--env.observation_width=256", "--eval.n_episodes=1",
        "--eval.batch_size=1", "--eval.use_async_envs=false", f"--output_dir={output}",
    ])  # fmt: skip
    lerobot_eval.eval_main()  # the lerobot-eval entry point, in this process so that it can be watched

    info = json.loads((output / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1 and len(info["per_task"]) == 1
    assert len(policy_frames) == 12  # one select_action per env step up to the episode limit
    config = MemoryVLAPolicy.from_pretrained(libero_checkpoint).config
    size = config.image_size
    first = policy_frames[0]
    assert first.shape == (1, 3, size, size) and first.dtype == torch.float32
    # LeRobot's env processor turns the render by 180 degrees (the datasets' orientation); MemoryVLA's
    # processors must not turn it again: what the policy saw is the render, flipped once, resized, and (the
    # checkpoint was trained with random crops of 90% of the area) its centre 90% resized back.
    raw = torch.from_numpy(raw_frames[0]).permute(2, 0, 1)[None].float() / 255  # [1, 3, 256, 256]
    assert config.augment_images

    def seen(image):
        bicubic = {"interpolation": InterpolationMode.BICUBIC, "antialias": True}
        image = TF.resize(image, [size, size], **bicubic).clamp(0, 1)
        side = int(size * 0.9**0.5)
        start = (size - side) // 2
        return TF.resized_crop(image, start, start, side, side, [size, size], **bicubic).clamp(0, 1)

    torch.testing.assert_close(first, seen(torch.flip(raw, dims=[2, 3])), atol=1e-5, rtol=0)
    assert (first - seen(raw)).abs().mean() > 0.02  # the check can tell the orientations apart


def test_libero_set_up_is_idempotent():
    from lerobot_policy_memoryvla.envs.libero_setup import link_assets, write_config

    assert link_assets() == link_assets() and (link_assets() / "scenes").is_dir()
    config = write_config()
    assert config.is_file() and write_config() == config
