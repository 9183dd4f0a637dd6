"""Long runs stay bounded, episode state survives a process boundary, evaluation during training changes
nothing, and actions are deterministic. The soak tests print what they measured (run with -s to see it)."""

import subprocess
import sys
import textwrap
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from helpers import (
    IMAGE_KEY,
    episode,
    make_policy,
    noise_for,
    observation_batch,
    prepared,
    processors,
    rollout,
    training_batch,
)


def rss_mib() -> float:
    """Resident set size of this process (Linux)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def state_shapes(policy) -> dict[str, tuple]:
    """Shapes of every tensor of the recurrent state: banks, counters and the action queue."""
    shapes = {k: tuple(v.shape) for k, v in policy.episode_state().items()}
    shapes["queue"] = tuple(policy.rollout.queue.shape)
    return shapes


def soak_policy():
    # One model call per select_action, the cheapest sampler: the bank consolidates at every call after L.
    return make_policy(n_action_steps=1, chunk_size=1, memory_length=4, num_inference_steps=1, cfg_scale=1.0)


def test_a_10000_call_episode_stays_bounded():
    policy = soak_policy().eval()
    L = policy.config.memory_length
    frames = [prepared(policy, observation_batch(policy.config, 1, seed=s)) for s in range(8)]
    checkpoints, shapes, rss = (10, 100, 1000, 10_000), {}, {}
    with torch.inference_mode():
        for call in range(1, 10_001):
            policy.select_action(frames[call % len(frames)])
            if call in checkpoints:
                state = policy.rollout.memory
                assert state.perceptual.lengths.item() == L and state.cognitive.lengths.item() == L
                shapes[call], rss[call] = state_shapes(policy), rss_mib()
    assert policy.rollout.calls.item() == 10_000
    assert (
        policy.rollout.memory.perceptual.timesteps[0, -1].item() == 9_999
    )  # the newest entry is never merged
    assert all(s == shapes[10] for s in shapes.values()), shapes
    growth = rss[10_000] - rss[1000]
    print(
        f"\n10,000-call episode: RSS (MiB) at calls {checkpoints}: {[round(rss[c], 1) for c in checkpoints]}"
    )
    print(f"RSS growth call 1,000 -> 10,000: {growth:+.1f} MiB; state shapes constant: {shapes[10]}")
    assert growth < 16, f"RSS grew by {growth:.1f} MiB over 9,000 calls"


def test_100_consecutive_episodes_with_resets():
    policy = soak_policy().eval()
    frames = [prepared(policy, observation_batch(policy.config, 2, seed=s)) for s in range(8)]
    rss, first_shapes = [], None
    with torch.inference_mode():
        for ep in range(100):
            policy.reset()
            steps = 5 + ep % 11  # episodes of 5 to 15 calls, some shorter and some longer than L
            for step in range(steps):
                policy.select_action(frames[(ep + step) % len(frames)])
            if ep % 3 == 0:
                policy.reset(env_ids=[ep % 2])  # a per-row reset in the middle of the batch
                policy.select_action(frames[0])
            lengths = policy.rollout.memory.perceptual.lengths
            assert (lengths <= policy.config.memory_length).all()
            first_shapes = first_shapes or state_shapes(policy)
            assert state_shapes(policy) == first_shapes
            rss.append(rss_mib())
    growth = rss[-1] - rss[9]
    print(
        f"\n100 episodes: RSS after episode 10 {rss[9]:.1f} MiB, after 100 {rss[-1]:.1f} MiB ({growth:+.1f})"
    )
    assert growth < 16


_RESUME = textwrap.dedent(
    """
    import sys, torch
    from safetensors.torch import load_file, save_file
    from lerobot_policy_memoryvla import MemoryVLAPolicy

    checkpoint, state_file, frames_file, out_file = sys.argv[1:]
    policy = MemoryVLAPolicy.from_pretrained(checkpoint)
    policy.load_episode_state(load_file(state_file))
    data = load_file(frames_file)
    actions = []
    with torch.inference_mode():
        for i in range(int(data["steps"])):
            batch = {k.split("/", 1)[1]: v for k, v in data.items() if k.startswith(f"{i}/")}
            noise = data.get(f"noise/{i}")
            actions.append(policy.select_action(batch, noise=noise))
    save_file({"actions": torch.stack(actions, 1).contiguous()}, out_file)
    """
)


def test_episode_state_resumes_in_another_process(tmp_path):
    policy = make_policy(n_action_steps=2).eval()
    policy.save_pretrained(tmp_path / "checkpoint")
    frames = episode(policy, 8, batch_size=3)
    reference = rollout(policy, frames)  # [3, 8, A]; model calls at steps 0, 2, 4, 6
    policy.reset()
    rollout(policy, frames[:4])  # two full chunks: the queue is empty, the next step calls the model
    (tmp_path / "script.py").write_text(_RESUME)
    python = [sys.executable, str(tmp_path / "script.py"), str(tmp_path / "checkpoint")]

    def resume(rows, name):
        save_file(
            {k: v.contiguous() for k, v in policy.episode_state(rows).items()}, tmp_path / f"{name}.state"
        )
        data = {"steps": torch.tensor(4)}
        for i, frame in enumerate(frames[4:]):
            for key in (IMAGE_KEY, "observation.language.tokens", "observation.language.attention_mask"):
                data[f"{i}/{key}"] = frame[key][rows].contiguous()
            if i % 2 == 0:  # the same noise as the reference's model calls 2 and 3
                data[f"noise/{i}"] = noise_for(policy, 3, 2 + i // 2)[rows].contiguous()
        save_file(data, tmp_path / f"{name}.frames")
        args = [str(tmp_path / f"{name}.{ext}") for ext in ("state", "frames", "out")]
        subprocess.run([*python, *args], check=True, capture_output=True, text=True)
        return load_file(tmp_path / f"{name}.out")["actions"]

    torch.testing.assert_close(resume([0, 1, 2], "all"), reference[:, 4:], rtol=0, atol=0)
    # Another batch size takes other float kernels: equal up to rounding, amplified a little by DDIM.
    torch.testing.assert_close(resume([2, 0], "subset"), reference[[2, 0], 4:], atol=1e-4, rtol=1e-4)


def _train_step(policy, optimizer, batch, seed):
    policy.train()
    torch.manual_seed(seed)  # augmentation, diffusion noise and CFG dropout
    optimizer.zero_grad()
    loss, _ = policy.forward(batch)
    loss.backward()
    grads = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
    optimizer.step()
    return loss.detach(), grads


def test_evaluation_during_training_changes_nothing():
    runs = []
    for evaluate in (False, True):
        policy = make_policy(seed=3)
        policy.config.augment_images = True
        optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
        first, second = (prepared(policy, training_batch(policy.config, seed=s)) for s in (1, 2))
        _train_step(policy, optimizer, first, seed=10)
        if evaluate:  # what lerobot-train's eval_freq does: eval mode, rollouts under inference_mode
            policy.eval()
            with torch.inference_mode():
                policy.reset()
                rollout(policy, episode(policy, 6, batch_size=3))
                policy.reset()
        runs.append(_train_step(policy, optimizer, second, seed=20))
    (loss_a, grads_a), (loss_b, grads_b) = runs
    torch.testing.assert_close(loss_b, loss_a, rtol=0, atol=0)
    assert grads_a.keys() == grads_b.keys() and len(grads_a) > 0
    for name in grads_a:
        torch.testing.assert_close(grads_b[name], grads_a[name], rtol=0, atol=0, msg=name)


def test_actions_do_not_depend_on_the_batch_position():
    policy = make_policy(n_action_steps=2).eval()
    frames = episode(policy, 4, batch_size=3)
    reference = rollout(policy, frames)
    order = [2, 0, 1]
    permuted = []
    policy.reset()
    with torch.inference_mode():
        for step, frame in enumerate(frames):
            batch = {k: (v[order] if torch.is_tensor(v) else v) for k, v in frame.items()}
            batch["task"] = [frame["task"][i] for i in order]
            noise = noise_for(policy, 3, step // 2)[order] if step % 2 == 0 else None
            permuted.append(policy.select_action(batch, noise=noise))
    torch.testing.assert_close(torch.stack(permuted, 1), reference[order], atol=1e-4, rtol=1e-4)


def test_same_seed_same_actions_across_save_and_load(tmp_path):
    policy = make_policy().eval()
    pre, post = processors(policy.config)
    raws = [observation_batch(policy.config, 2, seed=s) for s in range(5)]

    def run(p, pipeline_pre, pipeline_post):
        p.reset()
        torch.manual_seed(123)  # the sampler's noise comes from the global generator
        with torch.inference_mode():
            return torch.stack([pipeline_post(p.select_action(pipeline_pre(r))) for r in raws], 1)

    first = run(policy, pre, post)
    torch.testing.assert_close(run(policy, pre, post), first, rtol=0, atol=0)
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    from lerobot.policies.factory import make_pre_post_processors

    loaded = type(policy).from_pretrained(tmp_path)
    loaded_pre, loaded_post = make_pre_post_processors(loaded.config, pretrained_path=str(tmp_path))
    torch.testing.assert_close(run(loaded, loaded_pre, loaded_post), first, rtol=0, atol=0)
