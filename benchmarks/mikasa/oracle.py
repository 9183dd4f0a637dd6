"""Is the choice or the reaching what fails on RememberColor3? The no-memory policy told the target in words.

Copies a recorded RememberColor3-VLA-v0 dataset with each episode's instruction naming its target, by its
colour ("Touch the red cube.": the task's own question, answered) or by its place in the row ("Touch the
left cube.": no colour to match), lerobot-trains the ``cpu`` preset with ``memory_type=none`` on it (the
Mikasa benchmark's settings) and rolls it out from the benchmark's evaluation seed with the same words.
Every frame names the target, so nothing needs remembering: by colour, the success rate bounds what a
perfect memory of the cue could give this preset, data and training budget; by place, it measures the
reaching alone. The names come from resetting the env with each episode's recorded seed (the recorder's
seeds are contiguous when the expert never failed; the first state of every episode is checked against
the reset). The sampling noise is seeded per episode, so a rerun gives the same outcomes.

    python -m benchmarks.mikasa.oracle [--naming colour|place] [--steps 3000] [--episodes 100]
        [--dataset outputs/mikasa_1000/data_remembercolor3_vla_v0] [--output outputs/mikasa_oracle_<naming>]

Needs ``make mikasa`` and a recorded dataset (``python -m benchmarks.mikasa.memory_vs_none --episodes 1000`` records one). About
20 minutes of training per 3,000 steps and 2 of evaluation per 100 episodes on a 2-core CPU; a trained
checkpoint in ``--output`` is reused.
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from benchmarks.harness import load_checkpoint, play_episode
from benchmarks.mikasa.memory_vs_none import EVAL_SEED, RECORD_SEED, SETTINGS
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.envs.mikasa.env_config import OUTCOMES
from lerobot_policy_memoryvla.experiment import Study, interval_cell, wilson_interval

TASK = "RememberColor3-VLA-v0"
PLACES = ("right", "middle", "left")  # by the cube's lateral position y, as the robot faces the table


def target_place(state: dict) -> int:
    """Index into PLACES of the target in an ``expert_state()``: its rank by lateral position (0 = least y)."""
    lateral = {key: float(position[1]) for key, position in state["layout"].items()}
    return sorted(lateral, key=lateral.get).index(state["target"])


def target_instruction(env, naming: str = "colour") -> str:
    """The instruction that names the target: by its colour, or by its place in the row of cubes."""
    state = env.unwrapped.expert_state()
    if naming == "colour":
        name = env.unwrapped.COLOR_MAPPING[state["target"]][0].lower()  # 0.0.5: key -> (name, RGBA)
    else:
        name = PLACES[target_place(state)]
    return f"Touch the {name} cube."


def name_targets(source: Path, destination: Path, naming: str) -> Counter:
    """``source`` with every episode's instruction naming its target; videos are linked, not copied."""
    if (destination / "meta" / "info.json").exists():
        return Counter()
    destination.mkdir(parents=True)
    for entry in source.iterdir():
        if entry.name in ("meta", "data"):
            shutil.copytree(entry, destination / entry.name)
        else:
            (destination / entry.name).symlink_to(entry.resolve())
    env = make_mikasa_env(TASK)
    episodes_files = sorted((destination / "meta" / "episodes").rglob("*.parquet"))
    episode_ids: list[int] = []
    for path in episodes_files:
        table = pq.read_table(path, columns=["episode_index"])
        episode_ids += table["episode_index"].to_pylist()
    instructions, first_states = {}, {}
    for episode in sorted(episode_ids):
        observation, _ = env.reset(seed=RECORD_SEED + int(episode))
        instructions[episode] = target_instruction(env, naming)
        first_states[episode] = observation["agent_pos"]
    env.close()
    names = sorted(set(instructions.values()))
    task_index = {name: i for i, name in enumerate(names)}
    tasks = pd.DataFrame({"task_index": list(task_index.values())}, index=pd.Index(names, name="task"))
    tasks.to_parquet(destination / "meta" / "tasks.parquet")
    info = json.loads((destination / "meta" / "info.json").read_text())
    (destination / "meta" / "info.json").write_text(json.dumps(info | {"total_tasks": len(names)}, indent=4))
    for path in sorted((destination / "data").rglob("*.parquet")):
        frames = pq.read_table(path)
        episode, frame = frames["episode_index"].to_pylist(), frames["frame_index"].to_pylist()
        states = frames["observation.state"].to_pylist()
        for e, f, state in zip(episode, frame, states, strict=True):
            if f == 0 and not np.allclose(state, first_states[e], atol=1e-5):
                raise ValueError(
                    f"episode {e} of {source} does not start as seed {RECORD_SEED + e} does: its seeds "
                    "are not contiguous (the expert failed on some), so its targets are unknown"
                )
        column = frames.schema.get_field_index("task_index")
        index = pa.array([task_index[instructions[e]] for e in episode], frames.schema.field(column).type)
        pq.write_table(frames.set_column(column, "task_index", index), path)
    for path in episodes_files:
        table = pq.read_table(path)
        column = table.schema.get_field_index("tasks")
        named = pa.array(
            [[instructions[e]] for e in table["episode_index"].to_pylist()], table.schema.field(column).type
        )
        pq.write_table(table.set_column(column, "tasks", named), path)
    return Counter(instructions.values())


def rollout(checkpoint: Path, episodes: int, seed: int, naming: str) -> Counter:
    """Outcomes of ``episodes`` episodes from ``seed``, each told its target in words."""
    policy, pre, post = load_checkpoint(checkpoint)
    env = make_mikasa_env(TASK)
    outcomes = Counter()
    for episode_seed in range(seed, seed + episodes):
        observation, _ = env.reset(seed=episode_seed)
        policy.reset()
        torch.manual_seed(episode_seed)  # the sampling noise: reruns give the same outcomes
        success = play_episode(policy, pre, post, env, observation, target_instruction(env, naming))
        outcomes[env.outcome(success)] += 1
    env.close()
    return outcomes


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--dataset", type=Path, default=Path("outputs/mikasa_1000/data_remembercolor3_vla_v0")
    )
    parser.add_argument(
        "--naming",
        choices=("colour", "place"),
        default="colour",
        help="name the target by its colour (the task's own question) or by its place (no colour matching)",
    )
    parser.add_argument("--output", type=Path, help="default outputs/mikasa_oracle_<naming>")
    parser.add_argument(
        "--results",
        type=Path,
        default=Path(__file__).parent / "results",
        help="where the table and results go",
    )
    parser.add_argument("--steps", type=int, default=SETTINGS.steps)
    parser.add_argument("--episodes", type=int, default=100)
    args = parser.parse_args()
    args.output = args.output or Path(f"outputs/mikasa_oracle_{args.naming}")
    study = Study(args.output, args.results, f"oracle_{args.naming}")
    dataset = args.output / "named_targets_data"
    counts = name_targets(args.dataset, dataset, args.naming)
    if counts:
        study.clock.log(f"instructions of {args.dataset}: {dict(counts)}")
    settings = replace(SETTINGS, steps=args.steps).with_memory_type("none")

    def run() -> dict:
        checkpoint = study.checkpoint(dataset, "none named targets", settings)
        study.clock.log(f"rolling out {args.episodes} episodes from seed {EVAL_SEED}")
        outcomes = rollout(checkpoint, args.episodes, EVAL_SEED, args.naming)
        low, high = wilson_interval(outcomes["success"], args.episodes)
        return {
            "success": 100 * outcomes["success"] / args.episodes,
            "interval": [low, high],
            "episodes": args.episodes,
            "outcomes": {key: 100 * outcomes[key] / args.episodes for key in OUTCOMES},
            "train_steps": json.loads((checkpoint / "train_config.json").read_text())["steps"],
            "dataset": str(args.dataset),
        }

    result = study.variant(args.naming, run=run)
    study.publish(
        f"no memory, target named by its {args.naming}: {interval_cell(result)}; "
        + ", ".join(f"{k} {v:.0f}%" for k, v in result["outcomes"].items())
    )


if __name__ == "__main__":
    main()
