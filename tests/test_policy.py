"""MemoryVLAPolicy: the PCMB as recurrent state, history-window training, save/load."""

import math

import pytest
import torch
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from helpers import (
    IMAGE_KEY,
    episode,
    make_config,
    make_policy,
    noise_for,
    observation_batch,
    prepared,
    processors,
    rollout,
    training_batch,
    window_noise,
)
from lerobot_policy_memoryvla import MemoryVLAPolicy
from lerobot_policy_memoryvla.training_window import (
    episode_rows,
    episode_table,
    frame_index,
    memory_timesteps,
)


def test_policy_is_found_by_lerobot():
    assert get_policy_class("memoryvla") is MemoryVLAPolicy


def test_select_action_queues_a_chunk_per_model_call():
    policy = make_policy(n_action_steps=3, memory_length=16).eval()
    frames = episode(policy, 7)
    actions = rollout(policy, frames)
    assert actions.shape == (2, 7, 7)
    # T=7 steps with k=3 -> ceil(7/3) = 3 model calls, hence 3 bank entries.
    assert policy.rollout.calls.tolist() == [3, 3]
    assert policy.rollout.memory.perceptual.lengths.tolist() == [3, 3]
    assert policy.rollout.memory.cognitive.lengths.tolist() == [3, 3]
    assert policy.rollout.memory.perceptual.timesteps[0, :3].tolist() == [0.0, 1.0, 2.0]


@pytest.mark.parametrize(("steps", "k"), [(10, 4), (12, 4), (5, 1)])
def test_entries_written_equal_ceil_steps_over_k(steps, k):
    policy = make_policy(n_action_steps=k, chunk_size=8, memory_length=32).eval()
    rollout(policy, episode(policy, steps, batch_size=1))
    assert policy.rollout.memory.perceptual.lengths.item() == math.ceil(steps / k)


def test_bank_never_exceeds_capacity_over_1000_steps():
    policy = make_policy(
        n_action_steps=8, chunk_size=8, memory_length=4, num_inference_steps=1, cfg_scale=1.0
    )
    policy.eval()
    pre, _ = processors(policy.config)
    frame = pre(observation_batch(policy.config, 1))
    with torch.inference_mode():
        for _ in range(1000):
            policy.select_action(frame)
            assert policy.rollout.memory.perceptual.lengths.item() <= 4
    assert policy.rollout.calls.item() == 125 and policy.rollout.memory.cognitive.lengths.item() == 4


def test_actions_depend_on_history_through_memory():
    policy = make_policy(n_action_steps=1).eval()
    final = episode(policy, 1, seed=100)
    a = rollout(policy, episode(policy, 3, seed=0) + final)[:, -1]
    policy.reset()
    b = rollout(policy, episode(policy, 3, seed=50) + final)[:, -1]
    assert not torch.allclose(a, b)


def test_no_memory_baseline_ignores_history():
    policy = make_policy(n_action_steps=1, memory_type="none").eval()
    final = episode(policy, 1, seed=100)
    a = rollout(policy, episode(policy, 3, seed=0) + final, seed=0)[:, -1]
    policy.reset()
    b = rollout(policy, episode(policy, 3, seed=50) + final, seed=0)[:, -1]
    torch.testing.assert_close(a, b)
    assert policy.rollout.memory.perceptual is None and policy.rollout.memory.cognitive is None


def test_reset_acts_like_a_fresh_policy(tmp_path):
    policy = make_policy().eval()
    frames = episode(policy, 6)
    first = rollout(policy, frames)
    rollout(policy, episode(policy, 5, seed=9))  # something else in between
    policy.reset()
    again = rollout(policy, frames)
    torch.testing.assert_close(again, first, rtol=0, atol=0)
    policy.save_pretrained(tmp_path)
    fresh = MemoryVLAPolicy.from_pretrained(tmp_path)
    torch.testing.assert_close(rollout(fresh, frames), first, rtol=0, atol=0)


def test_rows_of_a_batch_are_independent():
    # No evaluation crop: the comparison is of the network's arithmetic on the frames as made here, which
    # DDIM's first step amplifies; the crop itself is computed per row (tests/test_processor.py).
    policy = make_policy(n_action_steps=2, augment_images=False).eval()
    frames = episode(policy, 5, batch_size=2)
    together = rollout(policy, frames)
    for row in range(2):
        policy.reset()
        alone = [{k: (v[row : row + 1] if torch.is_tensor(v) else v) for k, v in f.items()} for f in frames]
        actions, calls = [], 0
        with torch.inference_mode():
            for batch in alone:
                empty = policy.rollout is None or bool((policy.rollout.queue_pos >= 2).all())
                noise = noise_for(policy, 2, calls)[row : row + 1] if empty else None
                calls += int(empty)
                actions.append(policy.select_action(batch, noise=noise))
        # A batch of 1 and one of 2 take other BLAS kernels: float32 rounding that the 10 DDIM steps with
        # guidance amplify to ~1e-4 on some CPUs (8e-5 on an AMD EPYC). Rows that leaked into each other
        # would differ by the rows' own difference, O(1) here.
        torch.testing.assert_close(torch.stack(actions, 1), together[row : row + 1], atol=1e-3, rtol=1e-3)
    assert (together[0] - together[1]).abs().max() > 0.1  # the rows differ, so the check above has teeth


def test_reset_of_chosen_rows():
    policy = make_policy(n_action_steps=2).eval()
    frames = episode(policy, 4, batch_size=2)
    with torch.inference_mode():
        for f in frames[:3]:
            policy.select_action(f)
        policy.reset(env_ids=[1])
        assert policy.rollout.calls.tolist() == [2, 0]
        assert policy.rollout.memory.perceptual.lengths.tolist() == [2, 0]
        policy.select_action(frames[3])  # row 0 continues its queue, row 1 calls the model
    assert policy.rollout.calls.tolist() == [2, 1]
    assert policy.rollout.memory.cognitive.lengths.tolist() == [2, 1]


def test_batch_size_change_without_reset_is_an_error():
    policy = make_policy().eval()
    rollout(policy, episode(policy, 1, batch_size=2))
    with pytest.raises(ValueError, match="Batch size changed from 2 to 3"):
        rollout(policy, episode(policy, 1, batch_size=3))
    policy.reset()
    rollout(policy, episode(policy, 1, batch_size=3))


def test_drop_queued_actions_keeps_memory():
    policy = make_policy(n_action_steps=4).eval()
    frames = episode(policy, 2)
    rollout(policy, frames)
    policy.drop_queued_actions()
    rollout(policy, frames[:1])
    assert policy.rollout.calls.tolist() == [2, 2] and policy.rollout.memory.perceptual.lengths.tolist() == [
        2,
        2,
    ]


def test_predict_action_chunk_uses_the_same_memory():
    policy = make_policy().eval()
    frame = episode(policy, 1)[0]
    with torch.inference_mode():
        chunk = policy.predict_action_chunk(frame)
        policy.predict_action_chunk(frame)
    assert chunk.shape == (2, policy.config.chunk_size, 7)
    assert policy.rollout.memory.perceptual.lengths.tolist() == [2, 2]


def test_episode_state_resumes_elsewhere():
    policy = make_policy(n_action_steps=1).eval()
    frames = episode(policy, 5)
    reference = rollout(policy, frames)
    policy.reset()
    rollout(policy, frames[:3])
    saved = {k: v.clone() for k, v in policy.episode_state().items()}
    other = make_policy(n_action_steps=1).eval()  # same seed, same weights: "another process"
    other.load_episode_state(saved)
    later = []
    with torch.inference_mode():
        for i, f in enumerate(frames[3:]):
            later.append(other.select_action(f, noise=noise_for(other, 2, 3 + i)))
    torch.testing.assert_close(torch.stack(later, 1), reference[:, 3:], rtol=0, atol=0)


def test_inference_tensors_do_not_leak_into_training():
    policy = make_policy()
    policy.eval()
    rollout(policy, episode(policy, 2))
    policy.train()
    batch = prepared(policy, training_batch(policy.config))
    loss, _ = policy.forward(batch)
    loss.backward()
    assert all(p.grad is not None for p in policy.model.action_expert.parameters() if p.requires_grad)


def test_action_ensemble_queries_every_step():
    policy = make_policy(action_ensemble=True, ensemble_horizon=1).eval()
    frames = episode(policy, 3)
    with torch.inference_mode():
        for t, f in enumerate(frames):
            noise = noise_for(policy, 2, t)
            action = policy.select_action(f, noise=noise)
            assert policy.rollout.calls.tolist() == [t + 1, t + 1]
    chunk_policy = make_policy(n_action_steps=1).eval()
    first = rollout(chunk_policy, frames[:1])[:, 0]
    ensemble = make_policy(action_ensemble=True, ensemble_horizon=2).eval()
    with torch.inference_mode():
        torch.testing.assert_close(ensemble.select_action(frames[0], noise=noise_for(ensemble, 2, 0)), first)
    assert action.shape == (2, 7)


def test_ensemble_weights_follow_cosine_similarity():
    from lerobot_policy_memoryvla.rollout import EnsembleState

    state = EnsembleState.empty(1, 2, 3, 2)
    old = torch.tensor([[[9.0, 9.0], [1.0, 0.0], [0.0, 0.0]]])  # proposes [1, 0] for the next step
    _, state = state.step(old, alpha=0.1)
    new = torch.tensor([[[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]]])  # proposes [0, 1] now
    action, state = state.step(new, alpha=0.1)
    w_new, w_old = torch.softmax(torch.tensor([0.1 * 1.0, 0.1 * 0.0]), 0)
    torch.testing.assert_close(action, torch.tensor([[w_old * 1.0, w_new * 1.0]]))
    assert state.count.tolist() == [2]


def test_training_loss_and_gradients():
    policy = make_policy()
    policy.train()
    batch = prepared(policy, training_batch(policy.config, batch_size=3))
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss) and info["memory_frames"] == 4
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (3,)
    loss.backward()
    for name in (
        "cognition.llm",
        "cognition.vision_backbone",
        "memory.perceptual_stream",
        "memory.cognitive_stream",
    ):
        module = policy.model.get_submodule(name)
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters()), name


def test_window_loss_equals_sequential_single_frame_steps():
    policy = make_policy(memory_window=4, augment_images=False).eval()
    model = policy.model
    B, W = 2, 4
    batch = prepared(policy, training_batch(policy.config, batch_size=B, pad_frames=1))
    images = batch[IMAGE_KEY]
    tokens = batch["observation.language.tokens"].repeat_interleave(W, 0)
    mask = batch["observation.language.attention_mask"].repeat_interleave(W, 0)
    p, c = model.cognition(images.flatten(0, 1), tokens, mask)
    p, c = p.unflatten(0, (B, W)), c.unflatten(0, (B, W))
    windows = policy.training_windows(batch)
    t, valid, chunks, pad = windows.timesteps, windows.valid, windows.chunks, windows.chunk_pad
    draws = window_noise(policy, B, W)
    window = model.window_loss(p, c, t, valid, chunks, pad, list(range(W)), **draws)  # [B, W]
    # The same frames as W successive memory steps, each followed by the loss of its chunk.
    state = model.memory.empty_state(B)
    R = policy.config.repeated_diffusion_steps
    for k in range(W):
        p_k, c_k, state = model.memory.step(state, p[:, k], c[:, k], t[:, k], valid[:, k])
        per_frame = {name: d.view(R, B, W, *d.shape[2:])[:, :, k] for name, d in draws.items()}
        step_loss = model.action_expert.loss(p_k, c_k, chunks[:, k], pad[:, k], **per_frame)
        expected = torch.where(valid[:, k], step_loss, 0.0)  # padded slots are not supervised
        torch.testing.assert_close(window[:, k], expected, rtol=1e-5, atol=1e-6)
    # And the policy's forward is the mean over valid frames of that window loss.
    loss, _ = policy.forward(batch, **draws)
    expected = ((window * valid).sum(1) / valid.sum(1)).mean()
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)


def test_padded_frames_do_not_enter_the_bank_or_the_loss():
    policy = make_policy(memory_window=4, augment_images=False).eval()
    raw = training_batch(policy.config, batch_size=2, pad_frames=2)
    draws = window_noise(policy, 2, 4)
    loss = policy.forward(prepared(policy, raw), **draws)[0]
    raw[IMAGE_KEY][:, :2] = torch.rand_like(raw[IMAGE_KEY][:, :2])
    torch.testing.assert_close(policy.forward(prepared(policy, raw), **draws)[0], loss)
    raw[IMAGE_KEY][:, 2] = torch.rand_like(raw[IMAGE_KEY][:, 2])
    assert not torch.allclose(policy.forward(prepared(policy, raw), **draws)[0], loss)


def test_padded_slots_never_reach_the_vlm():
    policy = make_policy(memory_window=4)
    seen = []
    forward = policy.model.cognition.forward
    policy.model.cognition.forward = lambda images, *a: seen.append(images.shape[0]) or forward(images, *a)
    batch = prepared(policy, training_batch(policy.config, batch_size=3, pad_frames=2))
    batch[f"{IMAGE_KEY}_is_pad"][0] = False  # row 0: a full window; rows 1, 2: two padded slots each
    loss, info = policy.forward(batch)
    assert seen == [4 + 2 + 2] and info["vlm_frames"] == 8  # of 12 slots
    loss.backward()  # gradients flow through the scattered tokens
    assert policy.model.cognition.perceptual_compression.reduce.weight.grad.abs().sum() > 0


def test_window_timesteps_use_the_absolute_episode_position():
    config = make_config(memory_window=3, n_action_steps=2)  # stride 2, fps 10
    expected = torch.tensor([[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]])  # frames 4 and 10
    from_time = frame_index({"timestamp": torch.tensor([0.4, 1.0])}, None, config.fps)
    torch.testing.assert_close(memory_timesteps(from_time, config), expected)
    # With the dataset's episodes the frame index is the global index minus the episode's first one,
    # whatever the timestamps say (some datasets do not restart them per episode).
    episodes = episode_table([0, 1], [0, 30], [30, 20])
    batch = {
        "index": torch.tensor([4, 40]),
        "episode_index": torch.tensor([0, 1]),
        "timestamp": torch.tensor([9.9, 9.9]),
    }
    rows = episode_rows(episodes, batch)
    torch.testing.assert_close(memory_timesteps(frame_index(batch, rows, config.fps), config), expected)
    with pytest.raises(KeyError, match="episode_index 7"):
        episode_rows(episodes, {"index": torch.tensor([4]), "episode_index": torch.tensor([7])})


def test_wrong_window_length_is_reported():
    policy = make_policy(memory_window=4)
    batch = prepared(policy, training_batch(make_config(memory_window=3)))
    with pytest.raises(ValueError, match="memory_window 4"):
        policy.forward(batch)


def test_augmentation_is_shared_by_the_frames_of_a_window():
    from lerobot_policy_memoryvla.training_window import augment_windows

    frame = torch.rand(3, 32, 32)
    windows = torch.stack([frame, frame, frame])[None].repeat(2, 1, 1, 1, 1)  # [2, 3, 3, 32, 32]
    torch.manual_seed(0)
    out = augment_windows(windows)
    assert out.shape == windows.shape and out.min() >= 0 and out.max() <= 1
    torch.testing.assert_close(out[:, 0], out[:, 2])
    assert not torch.allclose(out[0], windows[0]) and not torch.allclose(out[0], out[1])


def test_optimizer_groups_and_freezing():
    policy = make_policy(optimizer_lr_vision=1e-6, freeze_llm=True)
    groups = policy.get_optim_params()
    assert [g.get("lr") for g in groups] == [1e-6, None]
    params = {id(p) for g in groups for p in g["params"]}
    assert not any(id(p) in params for p in policy.model.cognition.llm.parameters())
    assert all(id(p) in params for p in policy.model.action_expert.parameters())


def test_save_load_gives_identical_actions_through_the_pipelines(tmp_path):
    policy = make_policy(gripper_index=6).eval()
    pre, post = processors(policy.config)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"} <= {
        f.name for f in tmp_path.iterdir()
    }
    loaded = MemoryVLAPolicy.from_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    raws = [observation_batch(policy.config, 2, seed=s) for s in range(5)]

    def act(p, pr, po):
        p.reset()
        torch.manual_seed(123)
        with torch.inference_mode():
            return torch.stack([po(p.select_action(pr(dict(r)))) for r in raws])

    torch.testing.assert_close(act(loaded, pre2, post2), act(policy, pre, post), rtol=0, atol=0)


def test_tiny_policy_overfits_a_handful_of_chunks():
    policy = make_policy(untrained_output=True, memory_window=1, augment_images=False, cfg_dropout=0.0)
    batch = prepared(policy, training_batch(policy.config, batch_size=4, seed=3))
    draws = window_noise(policy, 4, 1, seed=11)  # a fixed evaluation draw of noise and timesteps
    policy.eval()
    with torch.no_grad():
        before = policy.forward(batch, **draws)[0].item()
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-2)
    policy.train()
    for _ in range(400):
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    policy.eval()
    with torch.no_grad():
        after = policy.forward(batch, **draws)[0].item()
    assert after < before / 10, (before, after)
