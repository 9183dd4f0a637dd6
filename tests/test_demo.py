"""The memory suite through lerobot-train / lerobot-eval, and the demo script end to end (tiny budgets)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.study import Clock, TrainSettings, evaluate, train
from lerobot_policy_memoryvla.envs import MemorySuiteEnv, record

ROOT = Path(__file__).parents[1]


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("suite")
    record(MemorySuiteEnv(task="ShellGame"), 4, root / "data", repo_id="local/data", progress=False)
    settings = TrainSettings(steps=2, batch_size=2, num_workers=0)
    return train(root / "data", root / "train", settings, Clock())


@pytest.mark.slow
@pytest.mark.parametrize("use_async", [False, True])
def test_lerobot_eval_on_the_suite_with_vectorised_envs(tiny_checkpoint, tmp_path, use_async):
    output = tmp_path / "eval"
    command = [
        str(Path(sys.executable).parent / "lerobot-eval"),
        f"--policy.path={tiny_checkpoint}",
        "--policy.device=cpu",
        "--env.type=memory_suite",
        "--env.task=ShellGame",
        "--env.image_size=64",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        f"--eval.use_async_envs={str(use_async).lower()}",
        f"--output_dir={output}",
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-4000:]
    info = json.loads((output / "eval_info.json").read_text())
    successes = info["per_task"][0]["metrics"]["successes"]
    assert len(successes) == 2 and all(isinstance(s, bool) for s in successes)
    assert info["overall"]["n_episodes"] == 2


@pytest.mark.slow
def test_evaluate_helper_reads_the_overall_metrics(tiny_checkpoint, tmp_path):
    overall = evaluate(
        tiny_checkpoint,
        MemorySuiteEnv(task="RememberColor-3"),
        tmp_path / "eval",
        Clock(),
        episodes=2,
        batch_size=2,
    )
    assert overall["n_episodes"] == 2 and 0.0 <= overall["pc_success"] <= 100.0


@pytest.mark.slow
def test_demo_script_end_to_end(tmp_path):
    output = tmp_path / "demo"
    command = [
        sys.executable,
        "-m",
        "examples.memory_demo",  # from the repository root, as `make demo` runs it
        "--output",
        str(output),
        "--episodes",
        "3",
        "--steps",
        "2",
        "--batch-size",
        "2",
        "--eval-episodes",
        "2",
        "--eval-seeds",
        "2",  # of the demo's three: two still pool; each seed is one more lerobot-eval per variant
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    rows = json.loads((output / "results.json").read_text())
    row = rows[0]
    assert row["task"] == "ShellGame" and abs(row["chance"] - 100 / 3) < 1e-6
    for variant in ("memory", "no memory"):  # two evaluation seeds of 2 episodes, pooled
        assert row[variant]["episodes"] == 4 and len(row[variant]["per_seed"]) == 2
        low, high = row[variant]["interval"]
        assert 0 <= low <= row[variant]["success"] <= high <= 100 and high - low > 20  # n=4: wide
    assert row["no memory, ensemble"]["episodes"] == row["no memory, whole chunk"]["episodes"] == 2
    assert (output / "results.png").stat().st_size > 0
    assert "with memory" in result.stdout and "results.png" in result.stdout
    # The memory checkpoint inspected on one episode, its attention map beside the bar plot.
    inspected = Path(row["inspected"])
    assert json.loads((inspected / "memory.json").read_text())["calls"]
    assert (output / "attention_shellgame.png").read_bytes() == (inspected / "attention.png").read_bytes()


@pytest.mark.slow
def test_outcome_breakdown_script(tiny_checkpoint, tmp_path):
    counts_file = tmp_path / "outcomes.json"
    command = [
        sys.executable,
        "-m",
        "benchmarks.memory_suite.outcomes",
        str(tiny_checkpoint),
        "--task=RememberColor-3",
        "--episodes=3",
        "--batch-size=2",  # a last batch of one env
        f"--json={counts_file}",
    ]
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-4000:]
    counts = json.loads(counts_file.read_text())
    outcomes = {k: v for k, v in counts.items() if k not in ("task", "episodes")}
    assert counts["episodes"] == 3 and sum(outcomes.values()) == 3
    assert set(outcomes) <= {"success", "wrong object", "out of time"}
    assert "| out of time |" in result.stdout  # every outcome has a row, also with no episodes
