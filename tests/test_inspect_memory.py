"""The memory probe (forward hooks that record what each call reads) and the inspector command built on it."""

import json
import subprocess
import sys
from pathlib import Path

import av
import pytest
import torch
from einops import rearrange
from PIL import Image

from benchmarks.study import Clock, TrainSettings, train
from helpers import episode, make_policy, noise_for, rollout
from lerobot_policy_memoryvla.envs import MemorySuiteEnv, record
from lerobot_policy_memoryvla.memory import RetrievalBlock
from lerobot_policy_memoryvla.probe import MemoryProbe, StreamRead, entry_spans

INSPECT = [sys.executable, "-m", "lerobot_policy_memoryvla.inspect_memory"]


def test_attention_weights_are_what_the_fused_kernel_applies():
    torch.manual_seed(0)
    block = RetrievalBlock(8, num_heads=2).eval()
    x, keys, values = torch.randn(2, 3, 8), torch.randn(2, 5, 8), torch.randn(2, 5, 8)
    mask = torch.tensor([[True] * 5, [True, True, False, False, False]])
    weights = block.attention_weights(x, keys, mask)  # [B, H, N, M]
    torch.testing.assert_close(weights.sum(-1), torch.ones(2, 2, 3))
    assert torch.all(weights[1, :, :, 2:] == 0)  # masked slots get nothing
    v = block._heads(block.v_proj, values)  # [B, H, M, D/H]
    read = block.attend(x, keys, values, mask)  # [B, N, D]
    torch.testing.assert_close(rearrange(weights @ v, "b h n d -> b n (h d)"), read, atol=1e-6, rtol=1e-5)


def test_the_probe_changes_no_action():
    policy = make_policy(n_action_steps=2, memory_length=3).eval()
    frames = episode(policy, 12, batch_size=2)
    reference = rollout(policy, frames)
    policy.reset()
    with MemoryProbe(policy) as probe:
        probed = rollout(policy, frames)
    assert torch.equal(probed, reference)  # bit-identical
    assert len(probe.calls) == 6  # one per two steps
    policy.reset()
    assert torch.equal(rollout(policy, frames), reference)  # and gone afterwards: no hook left
    assert not policy.model.memory._forward_hooks and not policy.model.memory._forward_pre_hooks


def test_a_memory_step_run_alone_is_recorded_without_an_image():
    # a benchmark replays cached tokens through the PCMB: its call has no frame, not the last call's
    policy = make_policy(n_action_steps=1, memory_length=3).eval()
    frames = episode(policy, 2, batch_size=1)
    memory = policy.model.memory
    with MemoryProbe(policy) as probe, torch.inference_mode():
        policy.select_action(frames[0], noise=noise_for(policy, 1, 0))
        N, d_p, d_c = (
            policy.model.cognition.num_perceptual_tokens,
            policy.config.perceptual_dim,
            policy.config.cognitive_dim,
        )
        memory(memory.empty_state(1), torch.randn(1, 1, N, d_p), torch.randn(1, 1, 1, d_c), torch.zeros(1, 1))
    assert probe.calls[0].images.shape[0] == 1  # the model call's own frame
    assert len(probe.calls) == 2 and probe.calls[1].images is None and probe.calls[1].perceptual is not None


@pytest.mark.parametrize("consolidation", ["merge", "fifo"])
def test_each_call_reads_a_distribution_over_the_banks_entries(consolidation):
    L = 3
    policy = make_policy(n_action_steps=1, memory_length=L, memory_consolidation=consolidation).eval()
    frames = episode(policy, 8, batch_size=1)
    with MemoryProbe(policy) as probe, torch.inference_mode():
        for t, batch in enumerate(frames):
            policy.select_action(batch, noise=noise_for(policy, 1, t))
    assert [float(c.timestep[0]) for c in probe.calls] == list(range(8))
    for stream in ("perceptual", "cognitive"):
        spans = entry_spans(probe.calls, stream, consolidation)  # checked against the bank's timesteps
        for k, call in enumerate(probe.calls):
            read = getattr(call, stream)
            n = min(k, L)
            assert int(read.lengths[0]) == n and len(spans[k]) == n
            weights = read.entry_weights()[0]
            if n:
                torch.testing.assert_close(weights.sum(), torch.tensor(1.0))
            assert torch.all(weights[n:] == 0)
            assert [first for first, _ in spans[k]] == read.timesteps[0, :n].tolist()
        covered = [t for first, last in spans[-1] for t in range(int(first), int(last) + 1)]
        if consolidation == "merge":  # the bank summarises the whole episode: spans cover every past call
            assert covered == list(range(7)) and any(last > first for first, last in spans[-1])
        else:  # FIFO keeps the last L calls, each alone
            assert covered == [4, 5, 6] and all(first == last for first, last in spans[-1])


def test_token_spread_is_one_for_an_even_read_and_zero_for_a_single_token():
    # one layer, row, head; two queries over L=2 slots of n=4 tokens, the second slot empty
    attention = torch.zeros(1, 1, 1, 2, 2, 4)
    attention[..., 0, 0, :] = 0.25  # the first query spreads its weight evenly over the entry's tokens
    attention[..., 1, 0, 2] = 1.0  # the second reads one token
    timesteps = torch.tensor([[0, 0]])
    read = StreamRead(timesteps, torch.tensor([1]), attention, timesteps, torch.tensor([2]))
    spread = read.token_spread()  # [B, L]
    torch.testing.assert_close(spread[0, 0], torch.tensor(0.5))  # the mean of 1 and 0 over the queries
    assert torch.isnan(spread[0, 1])  # an empty slot
    single = StreamRead(timesteps, torch.tensor([1]), attention[..., :1], timesteps, torch.tensor([2]))
    assert torch.isnan(single.token_spread()).all()  # one token per entry: nothing to spread over


def test_own_place_weight_is_one_for_a_read_by_place_and_one_over_n_for_an_even_read():
    # one layer, row, head; n=3 queries over L=2 slots of n=3 tokens (as the perceptual stream's)
    attention = torch.zeros(1, 1, 1, 3, 2, 3)
    attention[0, 0, 0, :, 0, :] = torch.eye(3) / 2  # each query reads its own place in the first entry
    attention[0, 0, 0, :, 1, :] = 1 / 6  # and the second entry evenly
    timesteps = torch.tensor([[0, 1]])
    read = StreamRead(timesteps, torch.tensor([2]), attention, timesteps, torch.tensor([2]))
    torch.testing.assert_close(read.own_place_weight(), torch.tensor([[1.0, 1 / 3]]))
    one_entry = StreamRead(timesteps, torch.tensor([1]), attention, timesteps, torch.tensor([2]))
    assert torch.isnan(one_entry.own_place_weight()[0, 1])  # an empty slot


@pytest.fixture(scope="module")
def suite_checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("inspect")
    record(MemorySuiteEnv(task="ShellGame"), 3, root / "data", repo_id="local/data", progress=False)
    settings = TrainSettings(steps=2, batch_size=2, num_workers=0, memory_burn_in=1)
    return train(root / "data", root / "train", settings, Clock()), root / "data"


def inspect(*args) -> subprocess.CompletedProcess:
    result = subprocess.run([*INSPECT, *args], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-4000:]
    return result


def check_episode(folder: Path, steps: int | None = None) -> dict:
    record = json.loads((folder / "memory.json").read_text())
    names = {"attention.png", "retrieved_frames.png", "patch_attention.png"}
    assert set(record["pictures"]) == names
    for name, size in record["pictures"].items():
        assert list(Image.open(folder / name).size) == size and min(size) >= 200, name
    if steps is not None:
        assert record["steps"] == steps
    timesteps = [call["timestep"] for call in record["calls"]]
    for k, call in enumerate(record["calls"]):
        for stream in ("cognitive", "perceptual"):
            entries = call[stream]["entries"]
            assert len(entries) == min(k, record["memory_length"])
            assert all(e["timestep"] in timesteps[:k] and e["span"][0] == e["timestep"] for e in entries)
            if entries:
                assert abs(sum(e["weight"] for e in entries) - 1) < 1e-5
        for entry in call["perceptual"]["entries"]:  # each patch's share of the entry's weight
            patches = torch.tensor(entry["patch_weights"])
            assert list(patches.shape) == record["patch_grid"] and abs(float(patches.sum()) - 1) < 1e-4
        if k:
            top = call["perceptual"]["most_attended"]
            weights = [e["weight"] for e in call["perceptual"]["entries"]]
            assert weights[top["entry"]] == max(weights)
            assert top["timestep"] == call["perceptual"]["entries"][top["entry"]]["timestep"]
    with av.open(str(folder / "episode.mp4")) as container:
        assert sum(1 for _ in container.decode(video=0)) == record["steps"]
    return record


@pytest.mark.slow
def test_the_inspector_on_env_episodes(suite_checkpoint, tmp_path):
    checkpoint, _ = suite_checkpoint
    output = tmp_path / "out"
    inspect(
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--env.type=memory_suite",
        "--env.task=ShellGame",
        "--n_episodes=2",
        f"--output_dir={output}",
    )
    folders = sorted(output.iterdir())
    assert [f.name for f in folders] == ["ShellGame_0_episode_0", "ShellGame_0_episode_1"]  # suite, task id
    for folder in folders:
        record = check_episode(folder)
        assert isinstance(record["success"], bool)
        assert [c["step"] for c in record["calls"]] == list(
            range(0, record["steps"], 4)
        )  # 4 actions per call


@pytest.mark.slow
def test_the_inspector_on_a_dataset_episode(suite_checkpoint, tmp_path):
    checkpoint, data = suite_checkpoint
    length = json.loads((data / "meta" / "info.json").read_text())["total_frames"]  # 3 episodes
    inspect(
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        "--dataset.repo_id=local/data",
        f"--dataset.root={data}",
        "--dataset.episode=1",
        f"--output_dir={tmp_path / 'out'}",
    )
    record = check_episode(tmp_path / "out" / "episode_1")
    assert record["success"] is None and 0 < record["steps"] < length


def test_the_inspector_explains_what_it_cannot_inspect(tmp_path):
    make_policy(memory_type="none").save_pretrained(tmp_path / "none")
    result = subprocess.run(
        [*INSPECT, f"--policy.path={tmp_path / 'none'}", "--env.type=memory_suite"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode != 0 and "memory_type='none': it has no memory bank to inspect" in result.stderr
    help_text = subprocess.run([*INSPECT, "--help"], capture_output=True, text=True, timeout=300).stdout
    assert "--policy.path" in help_text and "--dataset.episode" in help_text and "--env.type" in help_text
