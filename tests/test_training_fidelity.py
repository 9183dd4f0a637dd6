"""Training what the authors train: frame weighting, VLM passes, burn-in banks, the authors' sampler,
neutral-action padding, per-frame augmentation and the warnings about inconsistent settings."""

import logging

import numpy as np
import pytest
import torch

from helpers import (
    IMAGE_KEY,
    action_stats,
    make_config,
    make_policy,
    prepared,
    processors,
    training_batch,
    window_noise,
)
from lerobot_policy_memoryvla.training_window import augment_windows, frame_loss_weights


def total_weights(length: int, offsets: list[int], mean_length: float | None = None) -> np.ndarray:
    """Sum, over every window a uniform frame sampler can draw from one episode, of each frame's weight."""
    ends = torch.arange(length, dtype=torch.float64)  # every frame once: the sampler's expectation
    weights = frame_loss_weights(ends, torch.full_like(ends, length), offsets, mean_length)  # [n, S]
    total = np.zeros(length)
    frames = (ends[:, None] + torch.tensor(offsets, dtype=torch.float64)).long()  # [n, S]
    np.add.at(total, frames[frames >= 0].numpy(), weights[frames >= 0].double().numpy())
    return total


@pytest.mark.parametrize("stride", [1, 8])
@pytest.mark.parametrize("length", [40, 77, 130, 301, 520])
def test_every_frame_carries_the_same_expected_weight(length, stride):
    offsets = make_config(memory_window=16, n_action_steps=8, memory_stride=stride).window_offsets
    total = total_weights(length, offsets)
    assert total.max() / total.min() <= 1.1, (total.min(), total.max())
    np.testing.assert_allclose(total, 1.0, rtol=1e-6)  # exactly 1 per frame
    # A sample's weights sum to 1 on average: the loss keeps the scale of one frame's loss.
    ends = torch.arange(length, dtype=torch.float64)
    per_sample = frame_loss_weights(ends, torch.full_like(ends, length), offsets).sum(1)
    assert abs(float(per_sample.mean()) - 1.0) < 1e-6


def test_episode_weighting_gives_every_episode_the_same_total():
    offsets = make_config(memory_window=16, n_action_steps=8).window_offsets
    lengths = [40, 130, 520]
    mean = float(np.mean(lengths))
    totals = [total_weights(n, offsets, mean).sum() for n in lengths]
    np.testing.assert_allclose(totals, mean, rtol=1e-6)
    for n in lengths:  # and within an episode every frame alike
        episode = total_weights(n, offsets, mean)
        assert episode.max() / episode.min() <= 1.0 + 1e-6


def test_last_frame_loss_needs_no_weights():
    ends = torch.arange(50, dtype=torch.float64)
    weights = frame_loss_weights(ends, torch.full_like(ends, 50), [0])
    assert torch.equal(weights, torch.ones(50, 1))


def prompt(batch):
    return batch["observation.language.tokens"], batch["observation.language.attention_mask"]


def with_episodes(policy, batch, frames, lengths):
    """Puts samples at frames ``frames`` of episodes of ``lengths`` frames (one episode per row)."""
    B = len(frames)
    starts = np.cumsum([0, *lengths[:-1]])
    policy.set_episodes(list(range(B)), starts.tolist(), lengths)
    batch["episode_index"] = torch.arange(B)
    batch["index"] = torch.tensor(starts) + torch.tensor(frames)
    return batch


def test_forward_weights_each_supervised_frame_by_its_window_count():
    policy = make_policy(memory_window=4, augment_images=False).eval()  # stride 4
    B, W = 2, 4
    batch = prepared(policy, training_batch(policy.config, batch_size=B))
    batch = with_episodes(policy, batch, frames=[12, 30], lengths=[40, 33])
    draws = window_noise(policy, B, W)
    loss, _ = policy.forward(batch, **draws)
    windows = policy.training_windows(batch)
    valid = torch.ones(B, W, dtype=torch.bool)
    p, c = policy.model.encode(batch[IMAGE_KEY], valid, *prompt(batch))
    per_frame = policy.model.window_loss(
        p, c, windows.timesteps, valid, windows.chunks, windows.chunk_pad, [0, 1, 2, 3], **draws
    )
    # Row 0 (frame 12 of 40): every window frame is mid-episode, supervised by 4 windows: 1/4 each.
    # Row 1 (frame 30 of 33): frames 18, 22, 26, 30 are supervised by 4, 3, 2, 1 windows.
    weights = torch.tensor([[1 / 4] * 4, [1 / 4, 1 / 3, 1 / 2, 1.0]])
    torch.testing.assert_close(loss, (per_frame * weights).sum(1).mean(), rtol=1e-5, atol=1e-6)


def test_without_the_episodes_the_window_mean_is_used_with_a_warning(caplog):
    policy = make_policy(memory_window=4, augment_images=False).eval()
    batch = prepared(policy, training_batch(policy.config, batch_size=2))
    with caplog.at_level(logging.WARNING):
        policy.forward(batch)
        policy.forward(batch)
    assert sum("set_episodes" in r.message for r in caplog.records) == 1


def count_vlm_frames(policy):
    calls = []
    forward = policy.model.cognition.forward

    def counting(images, *args):
        calls.append((images.shape[0], torch.is_grad_enabled()))
        return forward(images, *args)

    policy.model.cognition.forward = counting
    return calls


def test_burn_in_frames_reach_the_vlm_without_gradients_and_padding_never():
    policy = make_policy(memory_window=3, memory_burn_in=4, augment_images=False)
    calls = count_vlm_frames(policy)
    raw = training_batch(make_config(memory_window=7), batch_size=3)  # 4 burn-in + 3 window slots
    batch = prepared(policy, raw)
    pad = torch.zeros(3, 7, dtype=torch.bool)
    pad[1, :3] = True  # row 1: 3 padded burn-in slots
    pad[2, :5] = True  # row 2: the whole burn-in and the first window slot
    batch[f"{IMAGE_KEY}_is_pad"] = pad
    loss, info = policy.forward(batch)
    assert calls == [(4 + 1 + 0, False), (3 + 3 + 2, True)]  # burn-in (no grad), then the window
    assert info["vlm_frames"] == 13 == int((~pad).sum())
    loss.backward()


def test_burn_in_bank_consolidates_like_inference_and_feeds_the_window():
    """Training with a burn-in reads what H + W successive memory steps (the inference memory step) read:
    with H + W > L the bank overflows and merges before the window's frames read it."""
    L, H, W = 4, 5, 3
    policy = make_policy(memory_window=W, memory_burn_in=H, memory_length=L, augment_images=False).eval()
    B = 2
    batch = prepared(policy, training_batch(make_config(memory_window=H + W), batch_size=B))
    batch = with_episodes(policy, batch, frames=[40, 45], lengths=[60, 60])
    draws = window_noise(policy, B, W)
    loss, _ = policy.forward(batch, **draws)

    valid = torch.ones(B, H + W, dtype=torch.bool)
    p, c = policy.model.encode(batch[IMAGE_KEY], valid, *prompt(batch))
    windows = policy.training_windows(batch)
    t, chunks, pad = windows.timesteps, windows.chunks, windows.chunk_pad
    memory, expert = policy.model.memory, policy.model.action_expert
    state = memory.empty_state(B)
    R = policy.config.repeated_diffusion_steps
    losses = []
    for k in range(H + W):
        if k == H:  # the bank the window starts from: full, and older than the last L frames (merged)
            assert bool(state.perceptual.valid.all())
            assert bool((state.perceptual.timesteps[:, 0] == t[:, 0]).all())  # the first entry survived
        p_k, c_k, state = memory.step(state, p[:, k], c[:, k], t[:, k])
        if k >= H:
            draw = {n: d.view(R, B, W, *d.shape[2:])[:, :, k - H] for n, d in draws.items()}
            losses.append(expert.loss(p_k, c_k, chunks[:, k - H], pad[:, k - H], **draw))
    weights = windows.weights
    torch.testing.assert_close(loss, (torch.stack(losses, 1) * weights).sum(1).mean(), rtol=1e-5, atol=1e-6)


def test_by_default_the_window_starts_from_a_bank_as_full_as_at_inference():
    """Without a burn-in setting: memory_length older frames with memory (a mid-episode inference call reads
    L entries), none without memory (it has no bank)."""
    from lerobot_policy_memoryvla import MemoryVLAConfig

    config = MemoryVLAConfig(preset="tiny", memory_length=6, memory_window=4, n_action_steps=2)
    assert config.memory_burn_in == 6 and config.memory_burn_in_stride == 2
    assert config.observation_delta_indices == [-18, -16, -14, -12, -10, -8, -6, -4, -2, 0]
    assert config.memory_burn_in + config.memory_window > config.memory_length  # the bank consolidates
    assert MemoryVLAConfig(preset="tiny", memory_type="none").memory_burn_in == 0
    assert MemoryVLAConfig(preset="tiny", memory_burn_in=0).memory_burn_in == 0  # asked for: no burn-in


def test_burn_in_offsets_and_delta_indices():
    config = make_config(memory_window=3, n_action_steps=4, memory_burn_in=2, memory_burn_in_stride=10)
    assert config.window_offsets == [-8, -4, 0]
    assert config.burn_in_offsets == [-28, -18]
    assert config.observation_delta_indices == [-28, -18, -8, -4, 0]
    assert make_config(memory_window=3, memory_burn_in=2).burn_in_offsets == [-16, -12]  # default stride
    with pytest.raises(ValueError, match="memory_burn_in"):
        make_config(memory_burn_in=-1)
    with pytest.raises(ValueError, match=r"memory_burn_in` \(2\) only fills the memory bank.*'none'"):
        make_config(memory_burn_in=2, memory_type="none")


@pytest.mark.parametrize(
    ("spacing", "expected"),
    [
        ("trailing", [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]),
        ("leading", [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]),
    ],
)
def test_ddim_timesteps(spacing, expected):
    policy = make_policy(timestep_spacing=spacing, clip_sample=spacing == "trailing")
    sampler = policy.model.action_expert.sampler
    sampler.set_timesteps(10)
    assert sampler.timesteps.tolist() == expected
    assert sampler.config.clip_sample == (spacing == "trailing")
    chunk = policy.predict_action_chunk(
        prepared(policy, {IMAGE_KEY: torch.rand(1, 3, 64, 64), "task": ["x"]})
    )
    assert torch.isfinite(chunk).all()
    with pytest.raises(ValueError, match="timestep_spacing"):
        make_config(timestep_spacing="linspace")


def test_neutral_padding_fills_past_the_end_and_is_supervised():
    config = make_config(gripper_index=6, action_padding="neutral")
    pre, _ = processors(config)
    assert "memoryvla_neutral_action_padding" in [type(s)._registry_name for s in pre.steps]
    raw = training_batch(config, batch_size=2)
    raw["action_is_pad"][0, -3:] = True
    out = pre(raw)
    actions, pad = out["action"], out["action_is_pad"]
    # The stats map [-1, 1] to [-1, 1]: normalised neutral motion is 0; the gripper keeps its value.
    assert torch.equal(actions[0, -3:, :6], torch.zeros(3, 6))
    torch.testing.assert_close(actions[0, -3:, 6], raw["action"][0, -3:, 6].clamp(-1, 1))
    torch.testing.assert_close(actions[1], raw["action"][1].clamp(-1, 1))
    # "neutral" supervises every step, padded or not (the loss ignores the pad flags); "mask" leaves the
    # padded ones out of the loss (they still enter the DiT as noisy inputs).
    unflagged = {**out, "action_is_pad": torch.zeros_like(pad)}
    for mode, ignores_flags in (("neutral", True), ("mask", False)):
        policy = make_policy(gripper_index=6, action_padding=mode, augment_images=False).eval()
        draws = window_noise(policy, 2, 4)
        flagged_loss = policy.forward(dict(out), **draws)[0]
        unflagged_loss = policy.forward(dict(unflagged), **draws)[0]
        assert bool(torch.isclose(flagged_loss, unflagged_loss)) == ignores_flags, mode


def test_neutral_padding_is_zero_motion_after_normalisation():
    """The authors' neutral action is 0 in normalised space: with percentiles that are not symmetric about 0
    a raw zero would normalise elsewhere (here to -1)."""
    config = make_config(gripper_index=6, action_padding="neutral")
    stats = action_stats(7)
    stats["action"]["q01"] = np.array([0.0] * 6 + [-1.0])
    stats["action"]["q99"] = np.array([2.0] * 6 + [1.0])
    pre, _ = processors(config, stats)
    raw = training_batch(config, batch_size=1)
    raw["action"] = raw["action"] + 1  # inside [q01, q99] = [0, 2]
    raw["action_is_pad"][0, -2:] = True
    actions = pre(raw)["action"]
    assert torch.equal(actions[0, -2:, :6], torch.zeros(2, 6))  # the middle of [0, 2], not raw 0
    torch.testing.assert_close(actions[0, -2:, 6], raw["action"][0, -2:, 6].clamp(-1, 1))  # held
    torch.testing.assert_close(actions[0, :-2, :6], raw["action"][0, :-2, :6] - 1)  # 2 (x - 0) / 2 - 1


def test_per_frame_augmentation_draws_for_every_frame():
    frame = torch.rand(3, 32, 32)
    windows = torch.stack([frame, frame, frame])[None]  # [1, 3, 3, 32, 32]
    torch.manual_seed(0)
    per_window = augment_windows(windows, "window")
    torch.manual_seed(0)
    per_frame = augment_windows(windows, "frame")
    torch.testing.assert_close(per_window[:, 0], per_window[:, 2])
    assert not torch.allclose(per_frame[:, 0], per_frame[:, 1])
    assert per_frame.shape == windows.shape and per_frame.min() >= 0 and per_frame.max() <= 1


def test_inconsistent_settings_are_named_in_warnings(caplog):
    with caplog.at_level(logging.WARNING):
        make_policy(n_action_steps=4, memory_stride=8)
    assert any("memory_stride=8" in r.message and "every 4 frames" in r.message for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        make_policy(action_ensemble=True, memory_stride=1, gripper_index=6)
    assert not caplog.records  # the ensemble calls every frame: stride 1 is consistent
    with caplog.at_level(logging.WARNING):
        make_policy()
    assert any("gripper_index" in r.message for r in caplog.records)
