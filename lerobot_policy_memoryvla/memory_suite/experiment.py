"""Record -> lerobot-train -> lerobot-eval on the memory suite, through the LeRobot CLIs.

Used by the demo (``examples/memory_demo.py``) and the ablation benchmark (``benchmarks/ablations.py``):
each run trains the tiny preset on recorded expert demonstrations and evaluates the checkpoint in the
gymnasium env, exactly as a user would from the shell.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .tasks import DEFAULTS, SuiteSettings

BIN = Path(sys.executable).parent
OFFLINE_ENV = {
    "HF_HUB_OFFLINE": "1",
    "HF_DATASETS_OFFLINE": "1",
    "SVT_LOG": "1",
    "TOKENIZERS_PARALLELISM": "false",
}


class Clock:
    """Prints progress lines stamped with the seconds since the start of the job."""

    def __init__(self):
        self.start = time.time()

    def elapsed(self) -> float:
        return time.time() - self.start

    def log(self, message: str) -> None:
        print(f"[{self.elapsed():6.0f} s] {message}", flush=True)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate, in percent."""
    if n == 0:
        return 0.0, 100.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # The interval always holds p and lies in [0, 1]; the clamps only undo rounding at p = 0 or 1
    # (300/300 gave an upper bound of 99.99999...).
    return 100 * max(0.0, min(p, centre - half)), 100 * min(1.0, max(p, centre + half))


def pooled(runs: list[dict]) -> dict:
    """Success over several evaluations (eval_info.json ``overall`` blocks) with its 95% Wilson interval,
    and each evaluation's rate."""
    n = sum(run["n_episodes"] for run in runs)
    successes = sum(round(run["pc_success"] * run["n_episodes"] / 100) for run in runs)
    return {
        "success": 100 * successes / n,
        "interval": wilson_interval(successes, n),
        "episodes": n,
        "per_seed": [run["pc_success"] for run in runs],
    }


def check_no_chunk_leak(suite: SuiteSettings, chunk_size: int, ensemble_horizon: int | None = None) -> None:
    """No action planned while the cue was visible may be executed in the choice phase, for any
    ``n_action_steps`` up to ``chunk_size`` (model calls every n steps from the reset) and, when given, for
    the action ensemble (a call every step, averaging the chunks of the last ``ensemble_horizon`` steps)."""
    choice = suite.cue_steps + suite.delay_steps
    for n in range(1, chunk_size + 1):
        for call in range(0, suite.cue_steps, n):  # the calls that see the cue
            if call + n - 1 >= choice:
                raise ValueError(
                    f"With n_action_steps={n} the chunk planned at step {call} (cue visible) is executed up to "
                    f"step {call + n - 1}, in the choice phase (from step {choice}): lengthen delay_steps."
                )
    if ensemble_horizon is not None and ensemble_horizon >= suite.delay_steps + 2:
        raise ValueError(
            f"The action ensemble averages chunks of the last {ensemble_horizon} steps: at the first choice "
            f"step (step {choice}) that includes chunks planned while the cue was visible. Need delay_steps >= "
            f"{ensemble_horizon - 1}, got {suite.delay_steps}."
        )


@dataclass
class TrainSettings:
    """lerobot-train settings of a CPU preset (the tiny one unless told) on a recorded dataset."""

    preset: str = "tiny"
    steps: int = 2000
    batch_size: int = 16
    lr: float = 1e-3
    # A window of 3 frames, 4 steps apart, reaches 8 steps back: to the cue (steps 0-3) from the first
    # steps of the choice phase (from step 8 with the default delay), where the choice is made. The
    # burn-in (3 frames, 12 more steps back) gives the window's first frames the bank inference has there
    # (the whole episode so far); without it they are supervised with a bank that lacks the cue.
    memory_window: int = 3
    memory_burn_in: int = 3
    n_action_steps: int = 4
    chunk_size: int = 8
    num_workers: int = 2
    seed: int = 1000
    # The paper's photometric/crop augmentation targets camera images; on the clean synthetic renders it
    # only slows learning down at this size and step count. gripper_index: the suite's 7-D arm actions.
    policy_overrides: dict[str, str] = field(
        default_factory=lambda: {"augment_images": "false", "gripper_index": "6"}
    )

    def arguments(self) -> list[str]:
        policy = {
            "type": "memoryvla",
            "preset": self.preset,
            "device": "cpu",
            "memory_window": self.memory_window,
            "memory_burn_in": self.memory_burn_in,
            "n_action_steps": self.n_action_steps,
            "chunk_size": self.chunk_size,
            "optimizer_lr": self.lr,
            **self.policy_overrides,
        }
        return [f"--policy.{k}={v}" for k, v in policy.items()] + [
            f"--steps={self.steps}",
            f"--batch_size={self.batch_size}",
            f"--num_workers={self.num_workers}",
            f"--seed={self.seed}",
            f"--log_freq={max(1, self.steps // 10)}",
            f"--save_freq={self.steps}",
            "--wandb.enable=false",
        ]


def run_cli(command: list[str], log_file: Path, clock: Clock, show: str) -> None:
    """Run a LeRobot CLI, keep its whole output in ``log_file`` and echo the lines matching ``show``."""
    log_file.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **OFFLINE_ENV}
    with open(log_file, "w") as out:
        process = subprocess.Popen(
            command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        shown = None
        for line in process.stdout:
            out.write(line)
            match = re.search(show, line)
            if match and match.group(0) != shown:  # lerobot-eval repeats its summary per group
                shown = match.group(0)
                clock.log("    " + shown)
        if process.wait() != 0:
            raise RuntimeError(f"{Path(command[0]).name} failed (exit {process.returncode}); see {log_file}")


def train(dataset: Path, output: Path, settings: TrainSettings, clock: Clock) -> Path:
    """lerobot-train on a local dataset; returns the final checkpoint directory."""
    command = [
        str(BIN / "lerobot-train"),
        *settings.arguments(),
        f"--dataset.repo_id=local/{dataset.name}",
        f"--dataset.root={dataset}",
        f"--output_dir={output}",
    ]
    run_cli(command, output.parent / f"{output.name}.log", clock, r"step:\S+ .*?loss:\S+")
    return output / "checkpoints" / "last" / "pretrained_model"


def evaluate(
    checkpoint: Path,
    task: str,
    output: Path,
    clock: Clock,
    episodes: int = 100,
    batch_size: int = 10,
    suite: SuiteSettings = DEFAULTS,
    seed: int = 100_000,
    policy_overrides: dict[str, str] | None = None,
) -> dict:
    """lerobot-eval in the memory-suite env with the ``suite`` settings the demonstrations were recorded
    with; returns eval_info.json's ``overall`` block (``policy_overrides``: e.g. another n_action_steps).

    The evaluation seeds start far from the recorder's, so no evaluated episode was demonstrated.
    """
    env_args = suite_env_args(task, suite)
    return evaluate_env(checkpoint, env_args, output, clock, episodes, batch_size, seed, policy_overrides)


def suite_env_args(task: str, suite: SuiteSettings = DEFAULTS) -> list[str]:
    """The ``--env.*`` arguments of a memory-suite task with the ``suite`` settings."""
    return ["--env.type=memory_suite", f"--env.task={task}"] + [
        f"--env.{k}={v}" for k, v in suite.task_kwargs().items()
    ]


def evaluate_env(
    checkpoint: Path,
    env_args: list[str],
    output: Path,
    clock: Clock,
    episodes: int = 100,
    batch_size: int = 10,
    seed: int = 100_000,
    policy_overrides: dict[str, str] | None = None,
) -> dict:
    """lerobot-eval of ``checkpoint`` in the env that ``env_args`` (``--env.*`` arguments) describe;
    returns eval_info.json's ``overall`` block."""
    command = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        *[f"--policy.{k}={v}" for k, v in (policy_overrides or {}).items()],
        *env_args,
        f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={batch_size}",
        "--eval.use_async_envs=false",
        f"--seed={seed}",
        f"--output_dir={output}",
    ]
    run_cli(command, output.parent / f"{output.name}.log", clock, r"'pc_success': [\d.]+")
    return json.loads((output / "eval_info.json").read_text())["overall"]


def inspect_memory(
    checkpoint: Path, env_args: list[str], output: Path, clock: Clock, episodes: int = 1, seed: int = 100_000
) -> list[Path]:
    """The memory inspector (``python -m lerobot_policy_memoryvla.inspect_memory``) on ``episodes`` episodes
    of the env ``env_args`` describes; returns the episodes' folders (pictures, video, memory.json)."""
    command = [
        sys.executable,
        "-m",
        "lerobot_policy_memoryvla.inspect_memory",
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        *env_args,
        f"--n_episodes={episodes}",
        f"--seed={seed}",
        f"--output_dir={output}",
    ]
    run_cli(command, output.parent / f"{output.name}.log", clock, r"\S+: \d+ calls, written to \S+")
    return sorted(p.parent for p in output.glob("*/memory.json"))


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")
