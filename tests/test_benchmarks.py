"""The memory experiments' skeleton (``experiment.Study``: record once, train once, one saved result per
variant, a published table), run through two benchmarks at smoke size, one per env type."""

import copy
import json
import subprocess
import sys
import types
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from helpers import run
from lerobot_policy_memoryvla.experiment import Study, bar_plot

ROOT = Path(__file__).parents[1]


def benchmark(module: str, *args: str) -> subprocess.CompletedProcess:
    """``python -m benchmarks.<module> ARGS`` from the repository root, as the benchmarks' READMEs run them."""
    return run(sys.executable, "-m", f"benchmarks.{module}", *args, cwd=ROOT)


def test_studies_side_by_side_on_one_output_keep_each_others_results(tmp_path):
    # two processes, one variant each, as the Mikasa README runs them: each loaded the file before the
    # other saved, and the last save must not drop the other's variant
    memory, no_memory = (Study(tmp_path / "work", tmp_path / "results", "x") for _ in range(2))
    memory.variant("task", "memory", run=lambda: {"success": 10.0})
    no_memory.variant("task", "no memory", run=lambda: {"success": 20.0, "seed": 1})
    memory.variant("other task", "memory", run=lambda: {"success": 30.0})
    reloaded = Study(tmp_path / "work", tmp_path / "results", "x").results
    assert reloaded == {
        "task": {"memory": {"success": 10.0}, "no memory": {"success": 20.0, "seed": 1}},
        "other task": {"memory": {"success": 30.0}},
    }


def test_a_recording_interrupted_part_way_is_recorded_again(tmp_path, monkeypatch):
    # LeRobot's meta/info.json exists from the first saved episode: its count tells a finished recording
    import lerobot_policy_memoryvla.experiment as experiment

    calls = []

    def fake_record(env, episodes, path, **kwargs):
        calls.append(episodes)
        (path / "meta").mkdir(parents=True)
        (path / "meta" / "info.json").write_text(json.dumps({"total_episodes": episodes}))
        return path, episodes

    monkeypatch.setattr(experiment, "record", fake_record)
    study = Study(tmp_path / "work", tmp_path / "results", "x")
    partial = tmp_path / "work" / "data_task" / "meta"
    partial.mkdir(parents=True)
    (partial / "info.json").write_text(json.dumps({"total_episodes": 1}))  # stopped after one of three
    env = types.SimpleNamespace(task="task")  # only its name is read: the recorder is faked
    assert study.dataset(env, 3, name="task") == tmp_path / "work" / "data_task"
    assert calls == [3]
    study.dataset(env, 3, name="task")  # now complete: reused
    assert calls == [3]


def test_more_demonstrations_are_recorded_in_parts_from_seeds_apart():
    from benchmarks.mikasa.memory_vs_none import recording_parts, row_key

    assert recording_parts(200, 0, 100) == [(0, 200)]
    assert recording_parts(200, 250, 100) == [(0, 200), (1000, 100), (2000, 100), (3000, 50)]
    seeds = [first for first, _ in recording_parts(200, 1000, 100)]
    assert seeds == [0, 1000, 2000, 3000, 4000, 6000, 7000, 8000, 9000, 10000, 11000]  # not cue_probe's 5000
    with pytest.raises(ValueError, match="--part-episodes 600: at most 500"):
        recording_parts(200, 600, 600)  # its seeds would run into the next part's
    assert row_key("T", "wrist", 1e-4, 400) == "T, wrist camera, 400 demonstrations, vision lr 0.0001"


def test_demonstrations_in_parts_are_recorded_and_merged_once(tmp_path, monkeypatch):
    import lerobot_policy_memoryvla.experiment as experiment

    def info(path, episodes):
        (path / "meta").mkdir(parents=True)
        (path / "meta" / "info.json").write_text(json.dumps({"total_episodes": episodes}))

    recorded, merged = [], []

    def fake_record(env, episodes, path, seed, **kwargs):
        recorded.append((seed, episodes))
        info(path, episodes)
        return path, episodes + 1  # one expert failure per part

    def fake_merge(datasets, output_repo_id, output_dir):
        merged.append([d.root.name for d in datasets])
        info(output_dir, sum(d.episodes for d in datasets))

    monkeypatch.setattr(experiment, "record", fake_record)
    monkeypatch.setattr(experiment, "merge_datasets", fake_merge)
    monkeypatch.setattr(
        experiment,
        "LeRobotDataset",
        lambda repo_id, root: types.SimpleNamespace(
            root=root, episodes=json.loads((root / "meta" / "info.json").read_text())["total_episodes"]
        ),
    )
    study = Study(tmp_path / "work", tmp_path / "results", "x")
    env = types.SimpleNamespace(task="task")
    path = study.demonstrations(env, [(0, 2), (1000, 1)], "task")
    assert path == tmp_path / "work" / "data_task_3_demonstrations"
    assert recorded == [(0, 2), (1000, 1)] and merged == [["data_task", "data_task_from_seed_1000"]]
    expert = study.results["experts"]["task, 3 demonstrations"]
    assert expert["tried"] == 5 and expert["parts"] == [[0, 2], [1000, 1]]
    assert study.demonstrations(env, [(0, 2), (1000, 1)], "task") == path  # all there: reused
    assert len(recorded) == 2 and len(merged) == 1
    study.demonstrations(env, [(0, 2), (2000, 1)], "task")  # the same total from another part: merged again
    assert recorded[-1] == (2000, 1) and merged[-1] == ["data_task", "data_task_from_seed_2000"]


def test_demonstrations_refuse_parts_that_share_a_first_seed(tmp_path):
    study = Study(tmp_path / "work", tmp_path / "results", "x")
    env = types.SimpleNamespace(task="task")
    with pytest.raises(ValueError, match=r"distinct first seeds.*\(0, 2\), \(0, 1\)"):
        study.demonstrations(env, [(0, 2), (0, 1)], "task")


@pytest.mark.slow
def test_a_checkpoint_with_fewer_steps_is_resumed_to_the_steps_asked_and_one_with_more_refused(tmp_path):
    from lerobot_policy_memoryvla.envs import MemorySuiteEnv
    from lerobot_policy_memoryvla.experiment import TrainSettings, trained_steps

    study = Study(tmp_path / "work", tmp_path / "results", "x")
    dataset = study.dataset(MemorySuiteEnv(task="ShellGame"), 2, name="data")
    settings = TrainSettings(steps=2, batch_size=2)
    first = study.checkpoint(dataset, "run", settings)
    run_dir = first.parents[2]
    assert trained_steps(run_dir) == 2
    weights = (first / "model.safetensors").read_bytes()
    assert study.checkpoint(dataset, "run", settings) == first  # the same steps: reused as it is
    assert (first / "model.safetensors").read_bytes() == weights

    longer = replace(settings, steps=4)
    assert study.checkpoint(dataset, "run", longer) == first  # "last" now points at step 4
    assert trained_steps(run_dir) == 4
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["000002", "000004", "last"]
    assert json.loads((first / "train_config.json").read_text())["steps"] == 4
    assert (first / "model.safetensors").read_bytes() != weights
    assert (tmp_path / "work" / f"{run_dir.name}_to_4.log").exists()
    with pytest.raises(ValueError, match="already trained for 4 steps"):
        study.checkpoint(dataset, "run", settings)


def test_the_cue_probe_scores_each_held_out_episode_and_splits_them_by_cue_length():
    from benchmarks.mikasa.cue_probe import cue_length_groups, ridge_hits

    rng = np.random.default_rng(0)
    y = np.arange(60) % 3
    x = np.eye(3)[y] * 5 + rng.normal(size=(60, 3))  # the class is in the features
    hits = ridge_hits(x, y, n_train=40)
    assert hits.shape == (20,) and hits.dtype == bool and hits.mean() > 0.9
    assert ridge_hits(rng.normal(size=(60, 3)), y, n_train=40).mean() < 0.7  # noise: near chance
    # acts_from 4 and 7 with calls of 4 actions: the first call's actions are all no-ops
    groups = cue_length_groups([0, 3, 4, 7], n_action_steps=4)
    assert groups["first call acts"].tolist() == [True, True, False, False]
    assert groups["first call all no-op"].tolist() == [False, False, True, True]
    assert list(cue_length_groups([1, 2], n_action_steps=4)) == ["first call acts"]  # empty groups left out


def test_the_read_capacity_trains_the_read_alone_and_keeps_the_collected_steps(tmp_path):
    import torch

    from benchmarks.mikasa.read_capacity import (
        ChoiceSteps,
        head_inputs,
        read_measures,
        train_heads,
        with_token_positions,
    )
    from helpers import make_policy

    policy = make_policy(optimizer_lr=1e-2)
    memory, E = policy.model.memory, 90
    N, d_p, d_c = (
        policy.model.cognition.num_perceptual_tokens,
        policy.config.perceptual_dim,
        policy.config.cognitive_dim,
    )
    torch.manual_seed(0)
    slots = torch.arange(E) % 3
    state = memory.empty_state(E)
    # one entry (t=0) whose perceptual tokens carry the slot as a faint direction; the current tokens are noise
    cue = torch.randn(E, N, d_p) + torch.eye(d_p)[slots][:, None, :]  # [E, N, d_p]
    state.perceptual.entries[:, 0], state.perceptual.lengths[:] = cue, 1
    state.cognitive.entries[:, 0], state.cognitive.lengths[:] = torch.randn(E, 1, d_c), 1
    steps = ChoiceSteps(
        state, torch.randn(E, 1, N, d_p), torch.randn(E, 1, 1, d_c), torch.full((E, 1), 8.0), slots, slots + 2
    )
    steps.save(tmp_path / "steps.pt", "synthetic, seed 0")
    loaded = ChoiceSteps.load(tmp_path / "steps.pt", "synthetic, seed 0")
    with pytest.raises(ValueError, match=r"another run \('synthetic, seed 0'\), not of 'synthetic, seed 1'"):
        ChoiceSteps.load(tmp_path / "steps.pt", "synthetic, seed 1")
    assert torch.equal(loaded.state.perceptual.entries[:, 0], cue) and torch.equal(loaded.slots, slots)
    assert torch.equal(loaded.rows(torch.tensor([4, 1])).p, steps.p[[4, 1]])

    args = types.SimpleNamespace(steps=200, every=200)
    assert torch.equal(head_inputs("first entry", None, steps)["perceptual tokens"], cue.flatten(1))
    current = train_heads("current", None, False, steps, 60, args, policy.config)
    assert current[-1]["perceptual tokens"] < 65  # noise: nothing to name the slot by
    before = {k: v.clone() for k, v in memory.state_dict().items()}
    frozen = train_heads("fused", memory, False, steps, 60, args, policy.config)
    assert frozen[-1]["perceptual tokens"] < 65  # an untrained read keeps too little of the faint cue
    assert all(torch.equal(v, memory.state_dict()[k]) for k, v in before.items())  # the frozen read stays
    trained_memory = copy.deepcopy(memory)
    trained = train_heads("fused", trained_memory, True, steps, 60, args, policy.config)
    assert trained[-1]["perceptual tokens"] > 75  # the read learns to carry what the entry holds
    assert not torch.equal(
        trained_memory.state_dict()["perceptual_stream.gate.proj.weight"],
        before["perceptual_stream.gate.proj.weight"],
    )
    assert head_inputs("fused", trained_memory, steps)["perceptual tokens"].shape == (E, N * d_p)
    placed = with_token_positions(memory)  # zero places: the same read until trained
    assert (
        placed.perceptual_stream.token_positions.shape == (N, d_p)
        and memory.perceptual_stream.token_positions is None
    )
    with torch.no_grad():
        assert torch.allclose(
            head_inputs("fused", placed, steps)["perceptual tokens"],
            head_inputs("fused", memory, steps)["perceptual tokens"],
        )
    measures = read_measures(trained_memory, steps)
    assert measures["perceptual: weight on the first frame's entry"] == pytest.approx(1.0)  # the only entry
    assert 0 < measures["perceptual: weight on its own place"] < 1
    assert 0 < measures["gate on the retrieved: cognitive"] < 1


def test_the_bar_plot_names_a_variant_missing_from_the_first_group(tmp_path, monkeypatch):
    # the Mikasa table's third variant exists only in a later task's group, and InterceptMedium has no
    # chance level: the legend must still name every variant and the chance line once
    import matplotlib.figure

    legends = []
    savefig = matplotlib.figure.Figure.savefig

    def record_legend(figure, *args, **kwargs):
        legends.append([text.get_text() for text in figure.axes[0].get_legend().get_texts()])
        return savefig(figure, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record_legend)
    result = {"success": 10.0, "interval": [5.0, 20.0]}
    groups = {
        "no chance": {"memory": result, "no memory": result},
        "later": {"memory": result, "no memory": result, "memory + entry gradient": result},
    }
    bar_plot(groups, {"no chance": None, "later": 100 / 3}, tmp_path / "plot.png")
    assert (tmp_path / "plot.png").stat().st_size > 0
    assert sorted(legends[0]) == sorted(["memory", "no memory", "memory + entry gradient", "chance"])


@pytest.mark.slow
def test_the_ablations_record_train_evaluate_publish_and_resume(tmp_path):
    args = ["--episodes", "3", "--steps", "2", "--eval-episodes", "2", "--only", "memory: none"]
    args += ["--output", str(tmp_path / "work"), "--results", str(tmp_path / "results")]
    first = benchmark("memory_suite.ablations", *args)
    results = json.loads((tmp_path / "results" / "ablations.json").read_text())
    assert results["experts"]["ShellGame"]["episodes"] == 3
    variant = results["variants"]["memory: none"]
    assert variant["memory_type"] == "none" and variant["episodes"] == 2 and 0 <= variant["success"] <= 100
    assert "| memory: none |" in (tmp_path / "results" / "ablations.md").read_text()
    assert "lerobot-train" in first.stdout
    second = benchmark("memory_suite.ablations", *args)  # resumes: nothing recorded, trained or evaluated
    assert "recording" not in second.stdout and "lerobot-train" not in second.stdout
    assert json.loads((tmp_path / "results" / "ablations.json").read_text()) == results


@pytest.mark.slow
def test_the_mikasa_benchmark_evaluates_with_the_failure_breakdown(tmp_path):
    args = ["--episodes", "2", "--steps", "2", "--eval-episodes", "1", "--far-seed-episodes", "1"]
    args += [
        "--variants",
        "no memory",
        "--camera",
        "wrist",
        "--vision-lr",
        "1e-4",
        "--output",
        str(tmp_path / "work"),
        "--results",
        str(tmp_path / "results"),
    ]
    benchmark("mikasa.memory_vs_none", *args)
    results = json.loads((tmp_path / "results" / "memory_vs_none.json").read_text())
    row = results["ShellGameTouch-VLA-v0, wrist camera, vision lr 0.0001"]["no memory"]
    run = tmp_path / "work" / "train_shellgametouch_vla_v0_wrist_camera_vision_lr_0_0001_no_memory"
    config = json.loads((run / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert config["image_key"] == "observation.images.wrist"  # the policy reads the hand camera
    assert config["vision_lr"] == 1e-4 and config["optimizer_lr"] == 1e-3  # only the backbones slower
    assert (tmp_path / "work" / "data_shellgametouch_vla_v0_wrist_camera").is_dir()  # one dataset per camera
    assert row["episodes"] == 1 and row["train_steps"] == 2 and row["seed"] == 4242424242
    assert row["far seeds"]["episodes"] == 1 and row["far seeds"]["seed"] == 7_000_000
    assert sum(row["outcomes"].values()) == pytest.approx(100.0)  # every episode has one outcome
    assert sum(group["episodes"] for group in row["by cue length"].values()) == 1  # split by the cue's length
    expert = results["experts"]["ShellGameTouch-VLA-v0, wrist camera"]
    assert expert["tried"] >= 2 and expert["action_noise"] == 0.1  # recorded with noise injection (DART)
    table = (tmp_path / "results" / "memory_vs_none.md").read_text()
    row_line = next(line for line in table.splitlines() if "| no memory |" in line)
    assert row_line.startswith("| ShellGameTouch-VLA-v0, wrist camera, vision lr 0.0001 | no memory |")
    assert f"| {expert['success']:.1f}% |" in row_line and "88.0%, 33.0%" in row_line  # the dataset's expert
    assert (tmp_path / "results" / "memory_vs_none.png").stat().st_size > 0


def test_the_cue_learnability_probe_scores_held_out_frames_and_the_cognitive_tokens_spread():
    import torch

    from benchmarks.mikasa.cue_learnability import PROBES, train_probe

    images = torch.rand(6, 3, 128, 128)  # 4 train, 2 held out
    slots = torch.tensor([0, 1, 2, 0, 1, 2])
    row = train_probe(
        PROBES[-1], images, slots, "Touch the cup.", steps=2, every=1, seed=0, n_train=4, batch=3
    )
    assert row["probe"] == "wrist p16 lr 0.001 vision 0.0001 llm 2x128 llm lr 0.0001"
    assert PROBES[-1].config().llm_lr == 1e-4 and PROBES[-1].config().vision_lr == 1e-4
    assert row["batch"] == 3 and [c["step"] for c in row["curve"]] == [1, 2]
    for point in row["curve"]:  # 2 held-out frames: 0, 1 or 2 right
        assert {point["perceptual tokens"], point["cognitive token"]} <= {0.0, 50.0, 100.0}
    # the token differs between two random images, and by far less than its own size
    assert 0 < row["cognitive spread at init"] < 100 and row["curve"][-1]["cognitive spread"] > 0


def test_a_recording_is_told_each_episodes_answer_from_its_labels_once(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from benchmarks.mikasa.told_slot import told, told_recording
    from helpers import write_dataset

    write_dataset(tmp_path / "recording", episodes=3, length=4)
    labels = tmp_path / "labels.json"
    labels.write_text(json.dumps({"seeds": [0, 1, 5], "slots": [2, 0, 2], "cue_steps": [1, 3, 5]}))
    target = told_recording(tmp_path / "recording", labels, tmp_path / "told")
    told_data = LeRobotDataset("local/told", root=target)
    starts = [int(i) for i in told_data.meta.episodes["dataset_from_index"]]
    assert [told_data[i + 3]["task"] for i in starts] == [told(2), told(0), told(2)]  # each episode's answer
    assert sorted(told_data.meta.tasks.index) == sorted({told(0), told(2)})
    original = LeRobotDataset("local/recording", root=tmp_path / "recording")
    assert original[0]["task"] == "Put the block in bowl 0"  # the recording itself is left as it was
    labels.write_text(json.dumps({"slots": [1, 1, 1]}))
    assert told_recording(tmp_path / "recording", labels, target) == target  # written once: not redone
    assert LeRobotDataset("local/told", root=target)[0]["task"] == told(2)
    labels.write_text(json.dumps({"slots": [1, 1]}))
    with pytest.raises(ValueError, match="labels 2 episodes; .* has 3"):
        told_recording(tmp_path / "recording", labels, tmp_path / "told again")


@pytest.mark.slow
def test_the_told_slot_benchmark_names_the_mug_over_the_ball_in_its_data_and_its_rollouts(tmp_path):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from benchmarks.harness import load_checkpoint, policy_batch
    from benchmarks.mikasa.told_slot import FAR, PAIRS, SLOTS, TASK, TOLD, ToldTheSlot, first_call_move, told
    from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
    from lerobot_policy_memoryvla.envs.mikasa.experts import touch_scene

    work, results_dir = tmp_path / "work", tmp_path / "results"
    args = ["--episodes", "2", "--steps", "2", "--eval-episodes", "1", "--effect-episodes", "3"]
    args += ["--far-seed-episodes", "1"]
    variants = ("no memory", "memory")
    benchmark(
        "mikasa.told_slot",
        *args,
        "--variants",
        ",".join(variants),
        "--output",
        str(work),
        "--results",
        str(results_dir),
    )
    results = json.loads((results_dir / "told_slot.json").read_text())
    key = "ShellGameTouch-VLA-v0, wrist camera, vision lr 0.0001, told the slot"
    assert set(results[key]) == set(variants)
    for variant in variants:
        assert set(results[key][variant]) == {*TOLD, FAR}
        for name, rollout in results[key][variant].items():
            assert rollout["seed"] == (7_000_000 if name == FAR else 4242424242)  # far: memory_vs_none's
            assert rollout["episodes"] == 1 and rollout["train_steps"] == 2
            assert sum(rollout["outcomes"].values()) == pytest.approx(100.0)
    assert results["experts"][key]["tried"] == 2  # seeds 0 and 1 both recorded: checked against the env below
    runs = {
        v: work / f"train_shellgametouch_vla_v0_wrist_camera_vision_lr_0_0001_told_the_slot_{v}"
        for v in ("no_memory", "memory")
    }
    for trained, memory_type in zip(runs.values(), ("none", "both"), strict=True):
        config = json.loads(
            (trained / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text()
        )
        assert config["memory_type"] == memory_type and config["image_key"] == "observation.images.wrist"
    data = work / "data_shellgametouch_vla_v0_wrist_camera_vision_lr_0_0001_told_the_slot"
    recorded = LeRobotDataset(f"local/{data.name}", root=data)
    env = make_mikasa_env(TASK)
    try:
        for episode in range(2):
            env.reset(seed=episode)
            ball = SLOTS[touch_scene(env).right]
            assert recorded.meta.episodes[episode]["tasks"] == [f"Touch the {ball} cup."]
            wrong = ToldTheSlot(env, shift=1).task_description()
            assert wrong.startswith("Touch the ") and wrong != f"Touch the {ball} cup."
    finally:
        env.close()
    assert set(results[f"{key}, instruction effect"]) == set(variants)
    for effect in results[f"{key}, instruction effect"].values():
        assert effect["episodes"] == 3 and effect["seed"] == 4242424242 and effect["train_steps"] == 2
        for score in ("cognitive token names the told mug", "first call heads for the told mug"):
            assert 0 <= effect[score] <= 100
        assert (
            effect["cognitive token: answers apart / episodes apart"] > 0
        )  # the three answers' tokens differ
    # the same frame and noise draw give the same move, another draw another: the move ratio's two terms
    policy, pre, post = load_checkpoint(runs["no_memory"] / "checkpoints" / "last" / "pretrained_model")
    env = make_mikasa_env(TASK, wrist_camera=True)
    try:
        observation, _ = env.reset(seed=0)
        batch = policy_batch([observation], [told(0)], pre)
        prompts = [
            policy_batch([observation], [told(k)], pre)["observation.language.tokens"] for k in range(3)
        ]
        assert not any(torch.equal(prompts[i], prompts[j]) for i, j in PAIRS)  # none cut
        move = first_call_move(policy, post, batch, noise_seed=5)
        assert move.shape == (2,) and np.array_equal(move, first_call_move(policy, post, batch, noise_seed=5))
        assert not np.array_equal(move, first_call_move(policy, post, batch, noise_seed=6))
    finally:
        env.close()
    markdown = (results_dir / "told_slot.md").read_text()
    assert (
        "| no memory | 2 | told a wrong mug |" in markdown
        and "| memory | 2 | told the right mug |" in markdown
    )
    assert "first call heads for the told mug" in markdown
