"""Runtime options users set at evaluation: torch.compile, DDIM steps and CFG scale on a loaded checkpoint,
autocast with an fp32 bank and sampler."""

import pytest
import torch

from helpers import episode, make_policy, noise_for, prepared, rollout, training_batch
from lerobot_policy_memoryvla import MemoryVLAConfig, MemoryVLAPolicy

# The numeric comparisons below use models trained without random crops, whose frames reach the network as
# the tests make them (no evaluation crop): they compare the network's arithmetic, which DDIM's first step
# amplifies (up to 1/sqrt(alpha_bar) ~ 2000 at t = 99 for the components it does not clip).
NO_CROP = {"augment_images": False}


@pytest.mark.slow
def test_compiled_memory_and_action_expert_give_the_same_actions():
    reference = make_policy(n_action_steps=2, **NO_CROP).eval()
    frames = episode(reference, 4)
    compiled = make_policy(n_action_steps=2, compile_model=True, **NO_CROP).eval()  # same seed, same weights
    assert compiled.state_dict().keys() == reference.state_dict().keys()  # checkpoints do not change
    torch.testing.assert_close(rollout(compiled, frames), rollout(reference, frames), atol=1e-5, rtol=1e-5)


def test_ddim_steps_and_cfg_scale_are_set_at_evaluation(tmp_path):
    policy = make_policy(num_inference_steps=3, cfg_scale=1.5)
    policy.save_pretrained(tmp_path)
    config = MemoryVLAConfig.from_pretrained(tmp_path)
    config.num_inference_steps, config.cfg_scale = (
        5,
        1.0,
    )  # --policy.num_inference_steps=5 --policy.cfg_scale=1
    loaded = MemoryVLAPolicy.from_pretrained(tmp_path, config=config)
    calls = []
    forward = loaded.model.action_expert.net.forward
    loaded.model.action_expert.net.forward = lambda x, *a, **k: (
        calls.append(x.shape[0]) or forward(x, *a, **k)
    )
    frame = episode(loaded, 1, batch_size=2)[0]
    with torch.inference_mode():
        loaded.predict_action_chunk(frame, noise=noise_for(loaded, 2, 0))
    assert calls == [2] * 5  # 5 DDIM steps, and CFG 1.0 skips the unconditional half of the batch


def test_autocast_keeps_the_bank_and_the_sampler_in_fp32():
    policy = make_policy(n_action_steps=1, **NO_CROP).eval()
    frames = episode(policy, 3)
    reference = rollout(policy, frames)
    policy.reset()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        actions = rollout(policy, frames)
        assert policy.rollout.memory.perceptual.entries.dtype == torch.float32
        chunk = policy.predict_action_chunk(frames[0])
    assert actions.dtype == chunk.dtype == torch.float32
    # bf16 DiT, same sampler: close to fp32's, up to the odd element that bf16 rounding flips through the
    # 10 denoising steps of this random-weight network (a 1.9 jump in one of 42 values, seen here)
    difference = (actions - reference).abs()
    assert difference.median() < 0.05 and (difference < 0.2).float().mean() > 0.9, difference
    train = make_policy()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, _ = train.forward(prepared(train, training_batch(train.config)))
    assert torch.isfinite(loss)
