"""Mikasa-Robo 1.0.0, the MemoryVLA paper's five tasks: MemoryVLA with memory against the same model without,
through the LeRobot CLIs.

For each task: record the privileged scripted expert's demonstrations (``python -m
lerobot_policy_memoryvla.envs.mikasa record``; its success rate is kept), lerobot-train the ``cpu`` preset
with ``memory_type=both`` (history windows with a burn-in that reaches back to the cue) and ``none`` (no
burn-in, which it cannot use), then lerobot-eval each checkpoint in ``--env.type=mikasa`` on the
benchmark's seeds (from 4242424242: the first 50 are the official protocol's 50) and on seeds far from them
(from 7,000,000: nothing is tuned to the evaluation seeds). Prints a table with 95% Wilson intervals,
chance, the expert's rate, the paper's MemoryVLA and pi0 numbers, and the failure breakdown (the right
target reached first but not held / a wrong target reached first / none reached). Writes
results/<name>.{json,md,png}. Resumable: a dataset, checkpoint or evaluation already in ``--output`` is
reused (a checkpoint trained for fewer than ``--steps`` is trained on to them), so two processes
(``--variants memory`` and ``--variants "no memory"``, ``--threads 1``) can train side by side before a
last run with both writes the table. ``--vision-lr`` trains the vision backbones at
their own lr (``--policy.vision_lr``) on the same demonstrations, in rows of their own.
``--more-episodes M`` adds M demonstrations to the ``--episodes`` from seed 0, recorded in parts of
``--part-episodes`` (from seeds 1000, 2000, ..., skipping the probes' 5000-5999; ``--record-processes`` of
them at a time) and merged by LeRobot's ``merge_datasets``; its rows are named by the merged count
("..., 400 demonstrations").

    python -m benchmarks.mikasa.memory_vs_none [--tasks ShellGameTouch-VLA-v0,...] [--steps N] [--camera wrist]
        [--vision-lr 1e-4] [--more-episodes 200 --record-processes 2] [--output outputs/mikasa]

Needs ``make mikasa``. Not part of CI: tens of minutes of training per variant on a 2-core CPU.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import yaml
from lerobot.utils.constants import OBS_IMAGES

from benchmarks.harness import study_parser
from lerobot_policy_memoryvla.envs import MikasaEnv
from lerobot_policy_memoryvla.envs.mikasa.env_config import OUTCOMES
from lerobot_policy_memoryvla.experiment import (
    Clock,
    Study,
    TrainSettings,
    bar_plot,
    evaluate,
    pooled,
    run_tag,
)
from lerobot_policy_memoryvla.presets import PRESETS, resized_llama

EVAL_SEED = 4242424242  # the evaluation seed of the Mikasa-Robo benchmark's protocol
FAR_SEED = 7_000_000  # seeds far from the benchmark's and the demonstrations'
RECORD_SEED = 0  # the first seed of the recorded demonstrations
# --more-episodes are recorded in parts, each from a multiple of SEED_BLOCK (a part of 100 tries about 102
# seeds), in order from 1000, skipping the block of the probes' episodes (cue_probe, read_capacity and
# cue_target's held-out cue frames: at most 480 from seed 5000), below the far seeds.
SEED_BLOCK = 1000
PROBE_SEEDS = range(5000, 6000)
# The paper's Table (Mikasa-Robo, 100 episodes per task): task -> (MemoryVLA, pi0) success in %.
PAPER = {
    "ShellGameTouch": (88, 33),
    "InterceptMedium": (24, 42),
    "RememberColor3": (44, 35),
    "RememberColor5": (30, 22),
    "RememberColor9": (20, 15),
}
# The cpu preset's LLM twice as wide (2 x 128): its EOS state learns the ball's slot on the cue frame
# (cue_learnability: 87% at step 600), which the preset's 2 x 64 does not (34% at step 800). One line of
# flow YAML, the form --policy.llm_config takes.
WIDE_LLM = yaml.safe_dump(
    resized_llama(PRESETS["cpu"]["llm_config"], 2, 128), default_flow_style=True, width=1 << 20
).strip()
# name -> (memory_type, policy overrides). The others after the first two are not the authors' training:
# entry gradients (memory_entry_gradient), a 4-head retrieval (the authors' block has one head), retrieval
# queries and keys placed by token (memory_token_positions), and a wider LLM (llm_config), with its
# no-memory twin, with entry gradients, with entry gradients and token positions, and with the episode's
# first frame kept in the training banks.
VARIANTS = {
    "memory": ("both", {}),
    "no memory": ("none", {}),
    "memory + entry gradient": ("both", {"memory_entry_gradient": "true"}),
    "memory + 4 heads": ("both", {"memory_num_heads": "4"}),
    "memory + token positions": ("both", {"memory_token_positions": "true"}),
    "memory + 4 heads + LLM 2 x 128": ("both", {"memory_num_heads": "4", "llm_config": WIDE_LLM}),
    "no memory + LLM 2 x 128": ("none", {"llm_config": WIDE_LLM}),
    "memory + 4 heads + entry gradient + LLM 2 x 128": (
        "both",
        {"memory_num_heads": "4", "memory_entry_gradient": "true", "llm_config": WIDE_LLM},
    ),
    # with the retrieval placed by token: the read that carried the slot when trained on it (read_capacity)
    "memory + 4 heads + entry gradient + LLM 2 x 128 + token positions": (
        "both",
        {
            "memory_num_heads": "4",
            "memory_entry_gradient": "true",
            "llm_config": WIDE_LLM,
            "memory_token_positions": "true",
        },
    ),
    # memory_keep_first_frame: every training bank that reaches past the start holds step 0 (the cue
    # frame), as every inference bank does; without it only 6 of an episode's 30 samples do
    "memory + 4 heads + entry gradient + LLM 2 x 128 + first frame kept": (
        "both",
        {
            "memory_num_heads": "4",
            "memory_entry_gradient": "true",
            "llm_config": WIDE_LLM,
            "memory_keep_first_frame": "true",
        },
    ),
}
# The cpu preset at the memory demo's settings: a call every 4 steps, chunks of 8, windows of 3 frames 4
# steps apart and a burn-in of 3 more (the 6 frames span 20 steps: step 0 is within reach of the samples
# at steps 0-20), lr 1e-3, no augmentation.
SETTINGS = TrainSettings(preset="cpu", steps=2000)
# The demonstrations' noise injection (DART): executed actions get this much Gaussian noise, the recorded
# ones are the expert's; at 0.1 (about 1 cm per step) the ShellGameTouch expert succeeded in 200 of the 203
# episodes tried from seed 0 (results/memory_vs_none.json, "experts").
ACTION_NOISE = 0.1
# --camera: the camera the policy reads. "top" is the paper's single third-person view (the base camera,
# which sees the mugs small, at the far side of the table); "wrist" is the hand camera, which looks down on
# them from close by (not the paper's input: a CPU-scale choice, and its rows are named so).
CAMERAS = ("top", "wrist")
VISION_LR_ROW = ", vision lr "  # the row name's suffix of --vision-lr


def variant_settings(name: str, steps: int, threads: int | None, row_overrides: dict) -> TrainSettings:
    """SETTINGS for the variant ``name`` of VARIANTS, with its row's policy overrides (camera, vision lr)."""
    memory_type, overrides = VARIANTS[name]
    return replace(
        SETTINGS,
        steps=steps,
        threads=threads,
        policy_overrides={**SETTINGS.policy_overrides, **row_overrides, **overrides},
    ).with_memory_type(memory_type)


def family(task: str) -> str:
    return task.split("-")[0]


def row_key(task: str, camera: str, vision_lr: float | None = None, demonstrations: int | None = None) -> str:
    """The table's row (and checkpoint) name of ``task`` seen through ``camera``, trained on
    ``demonstrations`` merged ones (None: the first recording alone), its vision backbones trained at
    ``vision_lr`` (None: the optimizer's lr); without ``vision_lr`` also the dataset's name."""
    key = task if camera == "top" else f"{task}, {camera} camera"
    key = key if demonstrations is None else f"{key}, {demonstrations} demonstrations"
    return key if vision_lr is None else f"{key}{VISION_LR_ROW}{vision_lr:g}"


def recording_parts(episodes: int, more: int, part: int) -> list[tuple[int, int]]:
    """``Study.demonstrations``' parts: ``episodes`` from RECORD_SEED (the recording every row without
    --more-episodes trains on), then ``more`` in parts of up to ``part`` episodes, each from the next
    multiple of SEED_BLOCK outside PROBE_SEEDS."""
    if part > SEED_BLOCK // 2:
        raise ValueError(
            f"--part-episodes {part}: at most {SEED_BLOCK // 2}, so that a part's seeds (its episodes and "
            f"the expert's failures) stay within the {SEED_BLOCK} from its first"
        )
    sizes = [min(part, more - done) for done in range(0, more, part)]
    # far more first seeds than sizes: zip stops at the sizes
    firsts = (s for s in range(SEED_BLOCK, FAR_SEED, SEED_BLOCK) if s not in PROBE_SEEDS)
    return [(RECORD_SEED, episodes), *zip(firsts, sizes, strict=False)]


def add_recording_arguments(parser) -> None:
    """The options of ``recording_parts`` and of their recording, shared with ``cue_target``."""
    parser.add_argument(
        "--action-noise", type=float, default=ACTION_NOISE, help="the recorder's DART noise; 0 = none"
    )
    parser.add_argument(
        "--more-episodes", type=int, default=0, help="demonstrations beyond --episodes, merged with them"
    )
    parser.add_argument("--part-episodes", type=int, default=100, help="episodes per part of --more-episodes")
    parser.add_argument(
        "--record-processes", type=int, default=1, help="parts recorded at a time, one process each"
    )


@dataclass(frozen=True)
class Demonstrations:
    """A task's recording as ``--episodes`` and ``--more-episodes`` ask for it."""

    path: Path  # the dataset to train on: the merge of the parts, or the one part
    parts: list[tuple[int, int]]  # (first seed, episodes) of each part, in the merge's order
    part_paths: list[Path]  # each part's dataset

    @property
    def merged(self) -> int | None:
        """The merge's episode count (the rows' "..., N demonstrations"); None for a single part."""
        return sum(n for _, n in self.parts) if len(self.parts) > 1 else None


def demonstrations(study: Study, task: str, camera: str, args) -> Demonstrations:
    """``task``'s expert demonstrations seen through ``camera`` (whole episodes: they hold still at the
    target after the first success) as ``args`` asks for them, recorded unless already there."""
    parts = recording_parts(args.episodes, args.more_episodes, args.part_episodes)
    env = MikasaEnv(task=task, end_on_success=False, wrist_camera=camera == "wrist")
    name = dataset_key(row_key(task, camera))
    path = study.demonstrations(env, parts, name, args.action_noise, args.record_processes)
    return Demonstrations(path, parts, study.part_paths(parts, name))


def dataset_key(key: str) -> str:
    """The dataset (and expert) name of the table's row ``key``: one recording serves every vision lr."""
    return key.split(VISION_LR_ROW)[0]


def chance(task: str) -> float | None:
    """A perfect reacher's success without memory: 1 / the number of candidates (None: no candidates)."""
    if family(task) == "ShellGameTouch":
        return 100 / 3
    digits = "".join(c for c in family(task) if c.isdigit())
    return 100 / int(digits) if family(task).startswith("RememberColor") else None


def main() -> None:
    parser = study_parser(__file__, __doc__, "outputs/mikasa", SETTINGS.steps)
    parser.add_argument("--tasks", default="ShellGameTouch-VLA-v0")
    parser.add_argument(
        "--far-seed-episodes", type=int, default=50, help=f"also evaluate from seed {FAR_SEED:,}; 0 = skip"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads of each lerobot-train")
    parser.add_argument(
        "--variants", default="memory,no memory", help=f"comma-separated, of {list(VARIANTS)}"
    )
    parser.add_argument(
        "--camera", default="top", choices=CAMERAS, help="the camera the policy reads (top: the paper's)"
    )
    parser.add_argument(
        "--vision-lr",
        type=float,
        default=None,
        help=f"the vision backbones' lr (--policy.vision_lr; default: the lr, {SETTINGS.lr:g})",
    )
    parser.add_argument("--name", default="memory_vs_none", help="results/<name>.{json,md,png}")
    add_recording_arguments(parser)
    args = parser.parse_args()
    study = Study(args.output, args.results, args.name)
    wrist = args.camera == "wrist"
    row_overrides = {"image_key": f"{OBS_IMAGES}.{args.camera}"} if wrist else {}
    if args.vision_lr is not None:
        row_overrides["vision_lr"] = f"{args.vision_lr:g}"
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        recording = demonstrations(study, task, args.camera, args)
        dataset = recording.path
        key = row_key(task, args.camera, args.vision_lr, recording.merged)
        for name in [v.strip() for v in args.variants.split(",")]:
            settings = variant_settings(name, args.steps, args.threads, row_overrides)

            def run(task=task, key=key, name=name, settings=settings, dataset=dataset) -> dict:
                checkpoint = study.checkpoint(dataset, f"{key} {name}", settings)
                tag = run_tag(checkpoint)
                row = evaluate_seed_sets(
                    checkpoint,
                    task,
                    args.output / f"eval_{tag}",
                    (args.eval_episodes, args.far_seed_episodes),
                    study.clock,
                    args.threads,
                    wrist,
                )
                row["train_steps"] = settings.steps  # Study.checkpoint trains or resumes to exactly these
                return row

            study.variant(key, name, run=run)
    tasks = {task: row for task, row in study.results.items() if task != "experts"}
    groups = {task: {name: row[name] for name in VARIANTS if name in row} for task, row in tasks.items()}
    experts = study.results.get("experts", {})
    study.publish(
        table(tasks, experts), lambda path: bar_plot(groups, {task: chance(task) for task in tasks}, path)
    )


def evaluate_seed_sets(
    checkpoint: Path,
    task: str,
    output: Path,
    episodes: tuple[int, int],
    clock: Clock,
    threads: int | None,
    wrist_camera: bool = False,
) -> dict:
    """``evaluate_outcomes`` on ``episodes[0]`` episodes from the benchmark's seed into ``output`` and, unless
    ``episodes[1]`` is 0, on that many from the far seeds into ``<output>_far`` (the row's "far seeds")."""
    row = evaluate_outcomes(checkpoint, task, output, episodes[0], EVAL_SEED, clock, threads, wrist_camera)
    if episodes[1]:
        far = output.with_name(f"{output.name}_far")
        row["far seeds"] = evaluate_outcomes(
            checkpoint, task, far, episodes[1], FAR_SEED, clock, threads, wrist_camera
        )
    return row


def evaluate_outcomes(
    checkpoint: Path,
    task: str,
    output: Path,
    episodes: int,
    seed: int,
    clock: Clock,
    threads: int | None,
    wrist_camera: bool = False,
) -> dict:
    """lerobot-eval of ``checkpoint`` on ``episodes`` episodes from ``seed`` (reused when already there):
    success with its interval and the outcome shares (``wrist_camera``: the env also renders the hand
    camera, for a policy that reads it)."""
    outcome_log = output.parent / f"{output.name}_outcomes.jsonl"
    if not (output / "eval_info.json").exists():
        clock.log(f"{task}: evaluating {checkpoint.parents[2].name} on {episodes} episodes from seed {seed}")
        outcome_log.unlink(missing_ok=True)
        env = MikasaEnv(task=task, wrist_camera=wrist_camera, outcome_log=str(outcome_log))
        evaluate(checkpoint, env, output, clock, episodes, seed=seed, threads=threads)
    overall = json.loads((output / "eval_info.json").read_text())["overall"]
    lines = [json.loads(line) for line in outcome_log.read_text().splitlines()]
    outcomes = Counter(line["outcome"] for line in lines)
    return {
        **pooled([overall]),
        "seed": seed,
        "outcomes": {key: 100 * outcomes[key] / overall["n_episodes"] for key in [*OUTCOMES, "failure"]},
        "by cue length": by_cue_length(lines),
    }


def by_cue_length(lines: list[dict]) -> dict:
    """Success split by whether the first model call (at step 0, where the cue is in view) already acts:
    its ``n_action_steps`` actions reach past the cue when actions act from an earlier step, so a policy
    without memory can start towards the target it sees. Empty for a task without targets to touch."""
    first_call = SETTINGS.n_action_steps
    touch = [line for line in lines if line.get("acts_from") is not None]
    groups = {
        "first call acts": [line for line in touch if line["acts_from"] < first_call],
        "first call all no-op": [line for line in touch if line["acts_from"] >= first_call],
    }
    return {
        name: {"episodes": len(group), "success": 100 * sum(line["success"] for line in group) / len(group)}
        for name, group in groups.items()
        if group
    }


def percent(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}%"


def table(results: dict, experts: dict, names=VARIANTS) -> str:
    """The markdown table of ``results`` (task -> variant -> row), the variants ``names`` in their order."""
    lines = [
        "| task | variant | success (95% interval) | episodes (official 50 first) | training steps "
        "| right target, not held | wrong target | none reached | far seeds: success | chance | expert "
        "| paper: MemoryVLA, pi0 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task, row in results.items():
        for name in names:
            if name not in row:
                continue
            r, o = row[name], row[name]["outcomes"]
            low, high = r["interval"]
            far = row[name].get("far seeds")
            far_cell = (
                f"{far['success']:.1f}% [{far['interval'][0]:.1f}, {far['interval'][1]:.1f}] (n={far['episodes']})"
                if far
                else "-"
            )
            expert = experts.get(dataset_key(task))
            memory_vla, pi0 = PAPER.get(family(task), (None, None))
            # a task without candidates to reach (InterceptMedium) has no breakdown, only success or failure
            keys = ("right target not held", "wrong target", "none reached")
            breakdown = " | ".join("-" if chance(task) is None else f"{o[key]:.1f}%" for key in keys)
            lines.append(
                f"| {task} | {name} | {r['success']:.1f}% [{low:.1f}, {high:.1f}] | {r['episodes']} | "
                f"{r['train_steps']:,} | {breakdown} | "
                f"{far_cell} | {percent(chance(task))} | {percent(expert and expert['success'])} | "
                f"{percent(memory_vla)}, {percent(pi0)} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
