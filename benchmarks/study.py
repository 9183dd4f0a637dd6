"""A memory study through the LeRobot CLIs: record expert demonstrations -> lerobot-train -> lerobot-eval,
for any env config of the plugin.

Used by the demo (``python -m examples.memory_demo``), the benchmarks and the end-to-end tests: each run
trains a CPU preset on recorded expert demonstrations and evaluates the checkpoint in the gymnasium env,
exactly as a user would from the shell. It lives beside the benchmarks, outside the installed package: the
package holds the policy, its envs and its CLIs; this is the skeleton of this project's experiments.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from lerobot_policy_memoryvla.envs.common import TaskEnvConfig
from lerobot_policy_memoryvla.envs.recording import record

BIN = Path(sys.executable).parent
OFFLINE_ENV = {
    "HF_HUB_OFFLINE": "1",
    "HF_DATASETS_OFFLINE": "1",
    "SVT_LOG": "1",
    "TOKENIZERS_PARALLELISM": "false",
}
# lerobot-train's checkpoint cadence (the run's end when sooner): a checkpoint of the cpu preset with the CNN
# is 16 MB; an hour of training on this CPU is 1,400-2,700 steps (Mikasa, one thread, memory / no memory).
CHECKPOINT_EVERY = 500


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
    memory_type: str = "both"
    memory_window: int = 3
    memory_burn_in: int | None = 3
    n_action_steps: int = 4
    chunk_size: int = 8
    # On a 2-core machine the training process decodes the small videos faster itself than it waits for
    # dataloader workers (200 steps of the demo's memory run: 56 s with 0 workers, 69 s with 2).
    num_workers: int = 0
    # torch's threads (OMP_NUM_THREADS) in the lerobot-train process; None: torch's default (every core).
    # Two runs of one thread each on two cores train 1.7x faster than the same runs one after the other.
    threads: int | None = None
    seed: int = 1000
    # The paper's photometric/crop augmentation targets camera images; on the clean synthetic renders it
    # only slows learning down at this size and step count. gripper_index: the suite's 7-D arm actions.
    policy_overrides: dict[str, str] = field(
        default_factory=lambda: {"augment_images": "false", "gripper_index": "6"}
    )

    def with_memory_type(self, memory_type: str) -> TrainSettings:
        """The same settings for another ``memory_type``; without a bank the burn-in, which only fills one,
        is left to the config's default (none)."""
        burn_in = self.memory_burn_in if memory_type != "none" else None
        return replace(self, memory_type=memory_type, memory_burn_in=burn_in)

    def arguments(self) -> list[str]:
        policy = {
            "type": "memoryvla",
            "preset": self.preset,
            "device": "cpu",
            "memory_type": self.memory_type,
            "memory_window": self.memory_window,
            **({} if self.memory_burn_in is None else {"memory_burn_in": self.memory_burn_in}),
            "n_action_steps": self.n_action_steps,
            "chunk_size": self.chunk_size,
            "optimizer_lr": self.lr,
            **self.policy_overrides,
        }
        return [
            *[f"--policy.{k}={v}" for k, v in policy.items()],
            f"--batch_size={self.batch_size}",
            f"--num_workers={self.num_workers}",
            f"--seed={self.seed}",
            "--wandb.enable=false",
            *self.length_arguments(),
        ]

    def length_arguments(self) -> list[str]:
        """How long the run is, and its logging and checkpoint cadence: all a resumed run is given. A run cut
        off (a session's end) resumes from at most CHECKPOINT_EVERY steps back."""
        return [
            f"--steps={self.steps}",
            f"--log_freq={max(1, self.steps // 10)}",
            f"--save_freq={min(self.steps, CHECKPOINT_EVERY)}",
        ]


def run_cli(
    command: list[str], log_file: Path, clock: Clock, show: str, env: dict[str, str] | None = None
) -> None:
    """Run a LeRobot CLI, keep its whole output in ``log_file`` and echo the lines matching ``show``
    (prefixed by the log's name, so that concurrent runs can be told apart); ``env``: extra variables."""
    log_file.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **OFFLINE_ENV, **(env or {})}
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
                clock.log(f"    {log_file.stem}: {shown}")
        if process.wait() != 0:
            raise RuntimeError(f"{Path(command[0]).name} failed (exit {process.returncode}); see {log_file}")


def _threads(threads: int | None) -> dict[str, str]:
    """The environment variable that gives a CLI's torch ``threads`` threads (none: torch's default)."""
    return {} if threads is None else {"OMP_NUM_THREADS": str(threads)}


def trained_steps(output: Path) -> int | None:
    """The step of the last checkpoint of the lerobot-train run in ``output`` (None: it has none)."""
    state = output / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(state.read_text())["step"] if state.exists() else None


def train(dataset: Path, output: Path, settings: TrainSettings, clock: Clock) -> Path:
    """lerobot-train on a local dataset; returns the final checkpoint directory. A run in ``output`` whose
    last checkpoint has fewer than ``settings.steps`` steps is resumed to them (``--resume``: its own
    config, weights and optimizer state; the lr schedule of these presets is constant, so only the data
    order differs from one run of all the steps); its output goes to ``<output>_to_<steps>.log``."""
    done = trained_steps(output)
    if done is not None and done >= settings.steps:
        raise ValueError(
            f"{output} is already trained for {done} steps, and steps={settings.steps} asks for no more: "
            "train in another output directory"
        )
    last = output / "checkpoints" / "last" / "pretrained_model"
    if done is None:
        shutil.rmtree(output, ignore_errors=True)  # cut off writing its first checkpoint: nothing to keep
        start = [
            *settings.arguments(),
            f"--dataset.repo_id=local/{dataset.name}",
            f"--dataset.root={dataset}",
            f"--output_dir={output}",
        ]
        log = output.parent / f"{output.name}.log"
    else:
        start = [
            f"--config_path={last / 'train_config.json'}",
            "--resume=true",
            f"--output_dir={output}",
            *settings.length_arguments(),
        ]
        log = output.parent / f"{output.name}_to_{settings.steps}.log"
    run_cli(
        [str(BIN / "lerobot-train"), *start], log, clock, r"step:\S+ .*?loss:\S+", _threads(settings.threads)
    )
    return last


def evaluate(
    checkpoint: Path,
    env: TaskEnvConfig,
    output: Path,
    clock: Clock,
    episodes: int = 100,
    batch_size: int = 10,
    seed: int = 100_000,
    policy_overrides: dict[str, str] | None = None,
    threads: int | None = None,
) -> dict:
    """lerobot-eval of ``checkpoint`` in ``env`` (the config the demonstrations were recorded with);
    returns eval_info.json's ``overall`` block (``policy_overrides``: e.g. another n_action_steps;
    ``threads``: torch's threads, as ``TrainSettings.threads``: one when another run shares the cores,
    whose threads would otherwise spin against these).

    The default seeds start far from the recorder's, so no evaluated episode was demonstrated.
    """
    command = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        *[f"--policy.{k}={v}" for k, v in (policy_overrides or {}).items()],
        *env.cli_args(),
        f"--eval.n_episodes={episodes}",
        f"--eval.batch_size={batch_size}",
        "--eval.use_async_envs=false",
        f"--seed={seed}",
        f"--output_dir={output}",
    ]
    clock.log(f"lerobot-eval {checkpoint} on {episodes} episodes from seed {seed} -> {output.name}")
    run_cli(command, output.parent / f"{output.name}.log", clock, r"'pc_success': [\d.]+", _threads(threads))
    return json.loads((output / "eval_info.json").read_text())["overall"]


def inspect_memory(
    checkpoint: Path, env: TaskEnvConfig, output: Path, clock: Clock, episodes: int = 1, seed: int = 100_000
) -> list[Path]:
    """The memory inspector (``python -m lerobot_policy_memoryvla.inspect_memory``) on ``episodes`` episodes
    of ``env``; returns the episodes' folders (pictures, video, memory.json)."""
    command = [
        sys.executable,
        "-m",
        "lerobot_policy_memoryvla.inspect_memory",
        f"--policy.path={checkpoint}",
        "--policy.device=cpu",
        *env.cli_args(),
        f"--n_episodes={episodes}",
        f"--seed={seed}",
        f"--output_dir={output}",
    ]
    run_cli(command, output.parent / f"{output.name}.log", clock, r"\S+: \d+ calls, written to \S+")
    return sorted(p.parent for p in output.glob("*/memory.json"))


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")


def run_tag(checkpoint: Path) -> str:
    """The slug of the run a model of ``Study.checkpoint``'s run folder belongs to
    (``train_<slug>/checkpoints/last/<model>``): the name its evaluations and logs go by."""
    return checkpoint.parents[2].name.removeprefix("train_")


class Study:
    """The skeleton of a memory experiment: expert demonstrations recorded once, checkpoints trained once,
    one result per variant kept in ``<output>/results.json`` as soon as it is done (a rerun resumes where
    it stopped), and the final table, results and plot written to ``<results_dir>/<name>.{md,json,png}``
    (the files the benchmark's README quotes)."""

    def __init__(self, output: Path, results_dir: Path, name: str):
        self.output, self.results_dir, self.name = Path(output), Path(results_dir), name
        self.output.mkdir(parents=True, exist_ok=True)
        self.clock = Clock()
        self._path = self.output / "results.json"
        self.results: dict = json.loads(self._path.read_text()) if self._path.exists() else {}

    def save(self) -> None:
        """Write the results, keeping what another process on the same ``output`` (a variant trained side by
        side) saved since this one started: the file on disk is merged under ours, key by key."""
        on_disk = json.loads(self._path.read_text()) if self._path.exists() else {}
        self.results = _merged(on_disk, self.results)
        partial = self._path.with_suffix(".json.partial")
        partial.write_text(json.dumps(self.results, indent=2) + "\n")
        partial.replace(self._path)  # atomic: a side-by-side process never reads half a file

    def dataset(
        self,
        env: TaskEnvConfig,
        episodes: int,
        seed: int = 0,
        name: str | None = None,
        action_noise: float = 0.0,
        use_videos: bool = True,
    ) -> Path:
        """``episodes`` expert demonstrations in ``env`` from ``seed`` in ``<output>/data_<name>`` (recorded
        unless all there: an interrupted recording is recorded again, with ``record``'s ``action_noise`` and
        ``use_videos``); the expert's success rate goes to ``results["experts"][name]``."""
        name = name or env.task
        path = self.output / f"data_{slug(name)}"
        info = path / "meta" / "info.json"  # LeRobot counts each saved episode there
        if info.exists() and json.loads(info.read_text())["total_episodes"] >= episodes:
            return path
        self.clock.log(f"{env.task}: recording {episodes} expert episodes from seed {seed} -> {path}")
        shutil.rmtree(path, ignore_errors=True)
        _, tried = record(
            env,
            episodes,
            path,
            repo_id=f"local/{path.name}",
            seed=seed,
            use_videos=use_videos,
            action_noise=action_noise,
        )
        self.results.setdefault("experts", {})[name] = {
            "episodes": episodes,
            "tried": tried,
            "success": 100 * episodes / tried,
            "action_noise": action_noise,
        }
        self.save()
        return path

    def checkpoint(self, dataset: Path, name: str, settings: TrainSettings) -> Path:
        """The last checkpoint of lerobot-train on ``dataset`` with ``settings``:
        trained unless there, resumed to ``settings.steps`` when there with fewer (more: an error, rather
        than a table that names the wrong step count)."""
        run = self.output / f"train_{slug(name)}"
        done = trained_steps(run)
        if done == settings.steps:
            return run / "checkpoints" / "last" / "pretrained_model"
        self.clock.log(
            f"{name}: lerobot-train ({settings.steps} steps{'' if done is None else f', from {done}'})"
        )
        return train(dataset, run, settings, self.clock)

    def variant(self, *keys: str, run: Callable[[], dict]) -> dict:
        """``results[keys[0]][keys[1]]...``, computed by ``run()`` and saved unless already there."""
        node = self.results
        for key in keys[:-1]:
            node = node.setdefault(key, {})
        if keys[-1] not in node:
            node[keys[-1]] = run()
            self.save()
        return node[keys[-1]]

    def publish(self, table: str, plot: Callable[[Path], None] | None = None) -> None:
        """Print ``table`` and write it, the results and (``plot(path)``) the figure to ``results_dir``."""
        self.results_dir.mkdir(parents=True, exist_ok=True)
        stem = self.results_dir / self.name
        stem.with_suffix(".md").write_text(table + "\n")
        stem.with_suffix(".json").write_text(json.dumps(self.results, indent=2) + "\n")
        if plot is not None:
            plot(stem.with_suffix(".png"))
        print("\n" + table + f"\n\nwrote {stem}.md, .json" + (", .png" if plot else ""))


def _merged(base: dict, update: dict) -> dict:
    """``base`` with ``update`` written over it, nested dicts merged rather than replaced."""
    merged = dict(base)
    for key, value in update.items():
        both_dicts = isinstance(value, dict) and isinstance(merged.get(key), dict)
        merged[key] = _merged(merged[key], value) if both_dicts else value
    return merged


def interval_cell(result: dict) -> str:
    """A pooled success rate as a table cell: rate, 95% interval and episode count."""
    low, high = result["interval"]
    return f"{result['success']:.1f}% [{low:.1f}, {high:.1f}] (n={result['episodes']})"


def bar_plot(
    groups: dict[str, dict[str, dict]], chance: dict[str, float], path: Path, title: str = ""
) -> None:
    """Success rates with their 95% intervals: one group of bars per key of ``groups`` ({group: {variant:
    pooled result}}), the group's chance level dashed (none drawn where it is None)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(dict.fromkeys(name for group in groups.values() for name in group))
    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(2.4 + (0.9 + 0.7 * len(variants)) * len(groups), 4.2))
    for i, name in enumerate(variants):
        for j, results in enumerate(groups.values()):
            if name not in results:
                continue
            rate, (low, high) = results[name]["success"], results[name]["interval"]
            x = j + (i - (len(variants) - 1) / 2) * width
            ax.bar(x, rate, width, color=f"C{i}", label=name)
            ax.errorbar(x, rate, yerr=[[rate - low], [high - rate]], color="black", capsize=3)
            ax.text(x, high + 2, f"{rate:.0f}%", ha="center", fontsize=8)
    for j, group in enumerate(groups):
        if (level := chance.get(group)) is not None:  # a task without candidates has no chance level
            ax.hlines(level, j - 0.45, j + 0.45, colors="black", linestyles="--", label="chance")
    ax.set_xticks(range(len(groups)), [textwrap.fill(group, 20) for group in groups], fontsize=8)
    ax.set_ylabel("success rate (%), 95% interval")
    ax.set_ylim(0, 115)
    if title:
        ax.set_title(title, fontsize=10)
    # every bar and line is labelled (a variant may be missing from the first groups): one entry per label
    handles, labels = ax.get_legend_handles_labels()
    entries = dict(zip(labels, handles, strict=True))
    ax.legend(entries.values(), entries.keys(), loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
