"""The cue-target diagnostic (``benchmarks.mikasa.cue_target``): a benchmark-side policy type whose loss
adds a cross-entropy on the cue frames' cognitive token, trained through lerobot-train and evaluated as a
plain memoryvla checkpoint."""

import json
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from benchmarks.mikasa.cue_target.configuration_cue_target import CUE_TARGET_TYPE, MemoryVLACueTargetConfig
from benchmarks.mikasa.cue_target.modeling_cue_target import MemoryVLACueTargetPolicy, plain_checkpoint
from helpers import IMAGE_KEY, action_stats, make_policy, prepared, run, training_batch, window_noise
from lerobot_policy_memoryvla import MemoryVLAPolicy

ROOT = Path(__file__).parents[1]
SLOTS, CUE_STEPS = [2, 0], [1, 3]  # episode 0 shows the cue on frame 0 only, episode 1 on frames 0-2


def cue_config(labels, **overrides) -> MemoryVLACueTargetConfig:
    fields = dict(memory_window=4, memory_length=4, memory_burn_in=0, n_action_steps=4, chunk_size=8)
    fields |= dict(
        num_inference_steps=3, augment_images=False, cue_labels=labels and str(labels), cue_weight=0.5
    )
    fields |= overrides
    return MemoryVLACueTargetConfig.for_camera(
        IMAGE_KEY, 7, 64, preset="tiny", device="cpu", fps=10.0, **fields
    )


@pytest.fixture
def labels(tmp_path):
    path = tmp_path / "labels.json"
    path.write_text(json.dumps({"seeds": [0, 1], "slots": SLOTS, "cue_steps": CUE_STEPS}))
    return path


def cue_batch(policy):
    """Sample 0: episode 0 at frame 0 (the window's three older frames are padding); sample 1: episode 1 at
    frame 14, its window's frames 2, 6, 10, 14. Their cue frames: sample 0's last, sample 1's first."""
    raw = training_batch(policy.config, batch_size=2, seed=3)
    raw[f"{IMAGE_KEY}_is_pad"] = torch.tensor([[True, True, True, False], [False] * 4])
    raw["timestamp"] = torch.tensor([0.0, 1.4])
    raw["episode_index"] = torch.tensor([0, 1])
    return prepared(policy, raw)


def test_the_cue_target_adds_the_cross_entropy_of_the_cue_frames_to_memoryvlas_loss(labels):
    torch.manual_seed(0)
    policy = MemoryVLACueTargetPolicy(cue_config(labels), load_pretrained_weights=False).train()
    plain = make_policy(seed=1, memory_window=4).train()
    plain.load_state_dict({k: v for k, v in policy.state_dict().items() if not k.startswith("cue_heads.")})
    batch = cue_batch(policy)
    noise = window_noise(policy, 2, len(policy.config.supervised_positions))
    loss, info = policy.forward(batch, noise=noise["noise"], timesteps=noise["timesteps"], drop=noise["drop"])
    action_loss, _ = plain.forward(
        batch, noise=noise["noise"], timesteps=noise["timesteps"], drop=noise["drop"]
    )
    assert info["cue_frames"] == 2
    images = batch[IMAGE_KEY][[0, 1], [3, 0]]  # [2, 3, H, W]: the two cue frames
    tokens, mask = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    slots = torch.tensor([SLOTS[0], SLOTS[1]])
    with torch.no_grad():
        p, c = policy.model.cognition(images, tokens, mask)  # [2, N_p, d_p], [2, 1, d_c]
        heads = policy.cue_heads
        expected = F.cross_entropy(heads["perceptual"](p.flatten(1)), slots)
        expected += F.cross_entropy(heads["cognitive"](c[:, 0]), slots)
    assert (loss - action_loss).item() == pytest.approx(0.5 * float(expected), rel=1e-4)
    assert info["cue_loss"] == pytest.approx(float(expected), rel=1e-4)
    loss.backward()
    for head in policy.cue_heads.values():  # the heads and the VLM learn from it
        assert head.weight.grad.abs().sum() > 0
    assert policy.model.cognition.llm.get_input_embeddings().weight.grad.abs().sum() > 0


def test_the_heads_alone_train_for_the_warmup_steps_then_the_action_loss_joins(labels):
    torch.manual_seed(0)
    policy = MemoryVLACueTargetPolicy(cue_config(labels, cue_warmup_steps=2), load_pretrained_weights=False)
    batch = cue_batch(policy)
    noise = window_noise(policy, 2, len(policy.config.supervised_positions))
    noise = dict(noise=noise["noise"], timesteps=noise["timesteps"], drop=noise["drop"])
    policy.eval()
    with torch.no_grad():  # evaluation calls neither count nor warm up
        joint, _ = policy.forward(batch, **noise)
    policy.train()
    alone, info = policy.forward(batch, **noise)
    assert info["heads_alone"] == 1.0 and "memory_frames" not in info  # the action loss was not computed
    assert alone.item() == pytest.approx(0.5 * info["cue_loss"], rel=1e-5)
    alone.backward()
    assert policy.cue_heads["cognitive"].weight.grad.abs().sum() > 0
    assert all(w.grad is None for w in policy.model.action_expert.parameters())
    per_sample, _ = policy.forward(batch, reduction="none", **noise)  # the second warm-up step
    assert per_sample.shape == (2,) and torch.allclose(per_sample, alone.detach())
    after, info = policy.forward(batch, **noise)  # the third: the action loss has joined
    assert info["heads_alone"] == 0.0 and after.item() == pytest.approx(joint.item(), rel=1e-4)
    assert after.item() > alone.item()


def test_a_cue_target_checkpoint_without_its_head_is_a_plain_memoryvla_one(labels, tmp_path):
    assert get_policy_class(CUE_TARGET_TYPE) is MemoryVLACueTargetPolicy  # lerobot finds it by its name
    torch.manual_seed(0)
    config = cue_config(labels)
    policy = MemoryVLACueTargetPolicy(config, load_pretrained_weights=False)
    pre, post = make_pre_post_processors(config, dataset_stats=action_stats(7))  # found by convention too
    source = tmp_path / "cue_target"
    for part in (policy, pre, post):
        part.save_pretrained(source)
    plain = plain_checkpoint(source, tmp_path / "plain")
    assert json.loads((plain / "config.json").read_text())["type"] == "memoryvla"
    loaded = MemoryVLAPolicy.from_pretrained(plain)  # strict: every weight there, the head's not
    assert type(loaded) is MemoryVLAPolicy and loaded.config.type == "memoryvla"
    own = {k: v for k, v in policy.state_dict().items() if not k.startswith("cue_heads.")}
    assert all(torch.equal(own[k], v) for k, v in loaded.state_dict().items())
    with pytest.raises(ValueError, match="holds a 'memoryvla' policy"):
        plain_checkpoint(plain, tmp_path / "again")  # a plain checkpoint has no head to strip


def test_the_cue_target_config_and_labels_are_checked(labels, tmp_path):
    with pytest.raises(ValueError, match="cue_labels"):
        cue_config(None)
    with pytest.raises(ValueError, match="augment_images"):
        cue_config(labels, augment_images=True)
    with pytest.raises(ValueError, match="memory_type='none'"):
        cue_config(labels, memory_type="none")
    with pytest.raises(ValueError, match="cue_warmup_steps must be >= 0; got -1"):
        cue_config(labels, cue_warmup_steps=-1)
    short = tmp_path / "short.json"
    short.write_text(json.dumps({"slots": [0, 1], "cue_steps": [1]}))
    with pytest.raises(ValueError, match="2 slots but 1 cue_steps"):
        MemoryVLACueTargetPolicy(cue_config(short), load_pretrained_weights=False)
    policy = MemoryVLACueTargetPolicy(cue_config(labels), load_pretrained_weights=False)
    batch = cue_batch(policy)
    batch["episode_index"] = torch.tensor([0, 2])
    with pytest.raises(IndexError, match="episode_index 2"):
        policy.forward(batch)


def test_each_taught_variant_is_published_after_its_untaught_twin_where_one_exists():
    from benchmarks.mikasa.cue_target.__main__ import UNTAUGHT, beside_untaught

    placed = f"{UNTAUGHT} + token positions"
    taught = {
        "200": {f"{UNTAUGHT} + cue target 1": {"success": 7.0}},
        "400": {f"{UNTAUGHT} + cue target 1": {"success": 5.0}, f"{placed} + cue target 1": {"success": 9.0}},
    }
    # memory_vs_none has the plain row on 200 and the placed one on 400, and rows cue_target does not use
    untaught = {
        "200": {UNTAUGHT: {"success": 14.0}, "no memory": {"success": 4.0}},
        "400": {placed: {"success": 8.0}},
        "800": {UNTAUGHT: {"success": 1.0}},
    }
    rows, names = beside_untaught(taught, untaught)
    assert names == [UNTAUGHT, f"{UNTAUGHT} + cue target 1", placed, f"{placed} + cue target 1"]
    assert list(rows) == ["200", "400"]
    assert list(rows["200"]) == [UNTAUGHT, f"{UNTAUGHT} + cue target 1"]
    assert rows["400"] == {placed: {"success": 8.0}} | taught["400"]


@pytest.mark.slow
def test_the_cue_target_benchmark_finds_each_episodes_seed_trains_and_evaluates_the_plain_policy(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from benchmarks.mikasa.cue_target.__main__ import UNTAUGHT
    from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
    from lerobot_policy_memoryvla.envs.mikasa.experts import touch_scene

    # two demonstrations from seed 0 and one more from seed 1000, recorded side by side and merged
    key = "ShellGameTouch-VLA-v0, wrist camera, 3 demonstrations, vision lr 0.0001"
    results_dir, work, demos = tmp_path / "results", tmp_path / "work", tmp_path / "demos"
    results_dir.mkdir()
    untaught = {"success": 14.0, "interval": [8.5, 22.1], "episodes": 100, "train_steps": 3000}
    untaught["outcomes"] = {"right target not held": 2.0, "wrong target": 34.0, "none reached": 50.0}
    (results_dir / "memory_vs_none.json").write_text(json.dumps({key: {UNTAUGHT: untaught}}))
    args = ["--episodes", "2", "--steps", "2", "--eval-episodes", "1", "--far-seed-episodes", "1"]
    args += ["--more-episodes", "1", "--part-episodes", "1", "--record-processes", "2"]
    args += [
        "--held-out-episodes",
        "2",
        "--output",
        str(work),
        "--results",
        str(results_dir),
        "--demonstrations",
        str(demos),
    ]
    run(sys.executable, "-m", "benchmarks.mikasa.cue_target", *args, cwd=ROOT)
    name = "data_shellgametouch_vla_v0_wrist_camera"
    labels = json.loads((work / f"cue_labels_{name}_3_demonstrations.json").read_text())
    experts = json.loads((demos / "results.json").read_text())["experts"]
    first, more = (
        experts["ShellGameTouch-VLA-v0, wrist camera"],
        experts["ShellGameTouch-VLA-v0, wrist camera, from seed 1000"],
    )
    merged = experts["ShellGameTouch-VLA-v0, wrist camera, 3 demonstrations"]
    assert merged["parts"] == [[0, 2], [1000, 1]] and merged["tried"] == first["tried"] + more["tried"]
    # each part's seeds, found from its own first seed; the recorder's last try succeeded, as each kept one
    assert labels["seeds"][:2] == sorted(labels["seeds"][:2]) and labels["seeds"][1] == first["tried"] - 1
    assert labels["seeds"][2] == 1000 + more["tried"] - 1
    recording = LeRobotDataset("local/merged", root=demos / f"{name}_3_demonstrations")
    part = LeRobotDataset("local/part", root=demos / f"{name}_from_seed_1000")
    assert (
        recording.meta.total_episodes == 3
    )  # the parts in order: the merge's last episode is the last part's
    last = int(recording.meta.episodes["dataset_from_index"][2])
    assert torch.equal(recording[last]["action"], part[0]["action"])
    env = make_mikasa_env("ShellGameTouch-VLA-v0")
    try:
        for seed, slot, cue_steps in zip(*labels.values(), strict=True):
            env.reset(seed=seed)
            assert (touch_scene(env).right, touch_scene(env).acts_from) == (slot, cue_steps)
    finally:
        env.close()
    results = json.loads((results_dir / "cue_target.json").read_text())[key]
    taught = results[f"{UNTAUGHT} + cue target 1"]
    assert taught["episodes"] == 1 and taught["train_steps"] == 2 and taught["far seeds"]["seed"] == 7_000_000
    held_out = taught["cue accuracy, 2 held-out cue frames from seed 5000"]  # scored by the trained heads
    for stream in ("perceptual", "cognitive"):  # each head's accuracy, from lerobot-train's log
        assert 0 <= taught[f"cue accuracy, {stream}, last log window"] <= 1
        assert held_out[stream] in (0.0, 50.0, 100.0)
    config = json.loads((Path(taught["plain checkpoint"]) / "config.json").read_text())
    assert config["type"] == "memoryvla" and "cue_labels" not in config and config["memory_entry_gradient"]
    trained = json.loads(
        (Path(taught["plain checkpoint"]).parent / "pretrained_model" / "train_config.json").read_text()
    )
    assert trained["dataset"]["root"] == str(demos / f"{name}_3_demonstrations")  # trained on the merge
    table = (results_dir / "cue_target.md").read_text()
    assert f"| {UNTAUGHT} | 14.0% [8.5, 22.1] |" in table and f"| {UNTAUGHT} + cue target 1 |" in table
