"""Is an entry that holds the answer retrieved and used? ShellGameTouch-VLA-v0 with the slot taught.

``memory_vs_none``'s policies choose a mug at chance, and ``cue_probe`` finds the ball's slot only weakly in
the cognitive token of the cue frame, which is what the bank stores. This trains ``memory_vs_none``'s row
"memory + 4 heads + entry gradient + LLM 2 x 128" (the hand camera, ``--vision-lr 1e-4``, the same 200
demonstrations, steps and seed) with one change: on every frame that shows the cue (the episode's first
``cue_steps`` frames), a linear head on the perceptual tokens and another on the cognitive token (what the
bank stores of the frame; ``cue_learnability``'s two heads) are trained to name the mug that hides the
ball, their cross-entropies (``--cue-weight``) added to the action loss
(``--policy.type=memoryvla_cue_target``, a benchmark-side policy type; ``lerobot-train`` through
``benchmarks.mikasa.cue_target.lerobot_train``).
Privileged and not the paper's training: the labels come from the simulator (each recorded episode's seed is
found again by its first frame, since the recorder skips the expert's failures, and reset). The checkpoint,
without the heads, is then an ordinary memoryvla policy and is evaluated as ``memory_vs_none`` evaluates
(lerobot-eval from the benchmark's seed and from the far seeds), its row beside the untaught one's. The
trained heads are also scored on the first frames of ``--held-out-episodes`` episodes that no demonstration
had: did the target teach the slot, or only fit the recorded episodes?

If the taught entry holds the slot on unseen episodes (those scores, and ``cue_probe`` on the checkpoint)
but the choice stays at chance, retrieval or the action expert does not use what the bank holds; if the
choice rises towards the told-the-mug bound (``told_slot``: 65-70%), the bottleneck was writing the cue.

``--more-episodes`` trains on more demonstrations, as ``memory_vs_none`` records and merges them (the
labels are found part by part, from each part's first seed). ``--untaught`` adds the target to another of
``memory_vs_none``'s memory variants, e.g. "... + token positions", whose read can keep where a token lies.
``--cue-warmup-steps`` trains the heads (and the VLM under them) alone for the first steps of ``--steps``,
so that the cue frames' tokens hold the slot before the action loss joins; ``--llm-lr`` gives the LLM its
own lr (``cue_learnability``: at the lr's 1e-3 its EOS state often collapses to a constant).

    python -m benchmarks.mikasa.cue_target [--cue-weight 1] [--cue-warmup-steps 0] [--llm-lr 1e-4] [--steps 3000] [--seed 1000]
        [--threads N]
        [--more-episodes 200 --record-processes 2] [--untaught "memory + ... + token positions"]
        [--demonstrations outputs/mikasa_dart] [--output outputs/mikasa_cue_target]

Needs ``make mikasa``. The untaught row on the same demonstrations, when ``memory_vs_none`` has it
(results/memory_vs_none.json), is shown beside the taught one.
Not part of CI: about 70 minutes of training on a 2-core CPU, then 11-14 + 6-7 of evaluation.
"""

from __future__ import annotations

import json
import re
import sys
from dataclasses import replace
from pathlib import Path

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import OBS_IMAGES, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from benchmarks.harness import load_checkpoint, policy_batch, study_parser
from benchmarks.mikasa.memory_vs_none import (
    FAR_SEED,
    RECORD_SEED,
    SETTINGS,
    VARIANTS,
    Demonstrations,
    add_recording_arguments,
    demonstrations,
    evaluate_seed_sets,
    row_key,
    table,
    variant_settings,
)
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.envs.mikasa.experts import touch_scene
from lerobot_policy_memoryvla.experiment import Study, run_tag

from .configuration_cue_target import CUE_TARGET_TYPE
from .modeling_cue_target import CUE_STREAMS, MemoryVLACueTargetPolicy, plain_checkpoint

TASK = "ShellGameTouch-VLA-v0"
CAMERA = "wrist"
UNTAUGHT = "memory + 4 heads + entry gradient + LLM 2 x 128"  # memory_vs_none's row this one changes
TAUGHT = " + cue target "  # between the untaught variant's name and the cue weight in a row's name
# A recorded first frame against its own seed's reset differs by about 0.018 on average (in [0, 1]: the
# video's compression), against another seed's by 0.05-0.06.
SAME_FRAME = 0.035
HELD_OUT_SEED = 5000  # cue_probe's first seed: episodes neither demonstrated nor evaluated
MAX_SKIPPED = 20  # expert failures in a row before the search gives up (3 of the first 203 failed)


def episode_labels(dataset: Path, first_seed: int = RECORD_SEED) -> dict[str, list[int]]:
    """Each recorded episode's seed, right mug and cue length (frames that show the ball), by episode
    index: its seed is the first one from the previous episode's on whose reset frame matches its first
    frame (the recorder tries seeds in order and skips the expert's failures)."""
    recording = LeRobotDataset(f"local/{dataset.name}", root=dataset)
    episodes = recording.meta.episodes
    if list(episodes["episode_index"]) != list(range(len(episodes))):
        raise ValueError(f"{dataset}: episode indices are not 0..{len(episodes) - 1}")
    env = make_mikasa_env(TASK, wrist_camera=True)
    labels: dict[str, list[int]] = {"seeds": [], "slots": [], "cue_steps": []}
    seed = first_seed
    for start in episodes["dataset_from_index"]:
        recorded = recording[int(start)][f"{OBS_IMAGES}.{CAMERA}"]  # [3, H, W] in [0, 1]
        for _ in range(MAX_SKIPPED + 1):
            observation, _ = env.reset(seed=seed)
            frame = torch.from_numpy(observation["pixels"][CAMERA]).permute(2, 0, 1).float() / 255
            if float((frame - recorded).abs().mean()) < SAME_FRAME:
                break
            seed += 1
        else:
            raise RuntimeError(
                f"{dataset}: episode {len(labels['seeds'])}'s first frame matches no seed up to {seed - 1}"
            )
        scene = touch_scene(env.env)
        for key, value in zip(labels, (seed, scene.right, scene.acts_from), strict=True):
            labels[key].append(value)
        seed += 1
    env.close()
    return labels


def labels(study: Study, recording: Demonstrations) -> Path:
    """The JSON file of ``episode_labels`` for ``recording``'s dataset: found part by part from each part's
    first seed, each part's labels kept in a file of its own, and joined in the merge's order."""
    joined: dict[str, list[int]] = {}
    for (seed, _), path in zip(recording.parts, recording.part_paths, strict=True):
        part_file = study.output / f"cue_labels_{path.name}.json"
        if not part_file.exists():
            study.clock.log(f"finding the seeds of {path}'s episodes, from seed {seed}")
            part_file.write_text(json.dumps(episode_labels(path, seed)) + "\n")
        for label, values in json.loads(part_file.read_text()).items():
            joined.setdefault(label, []).extend(values)
    merged = study.output / f"cue_labels_{recording.path.name}.json"
    if recording.merged:
        merged.write_text(json.dumps(joined) + "\n")
    return merged


def held_out_accuracy(checkpoint: Path, episodes: int, first_seed: int = HELD_OUT_SEED) -> dict[str, float]:
    """The trained heads' accuracy (stream -> %) on the first frame, which shows the cue, of ``episodes``
    episodes from ``first_seed``, none of them demonstrated: what the target taught beyond the recording."""
    policy, pre, _ = load_checkpoint(checkpoint, MemoryVLACueTargetPolicy)
    env = make_mikasa_env(TASK, wrist_camera=True)
    hits = dict.fromkeys(CUE_STREAMS, 0)
    for seed in range(first_seed, first_seed + episodes):
        observation, _ = env.reset(seed=seed)
        batch = policy_batch([observation], [env.task_description()], pre)
        with torch.inference_mode():
            p, c = policy.model.cognition(
                batch[policy.config.camera_key],
                batch[OBS_LANGUAGE_TOKENS],
                batch[OBS_LANGUAGE_ATTENTION_MASK],
            )  # [1, N_p, d_p], [1, 1, d_c]
            logits = policy.cue_logits(p, c)  # stream -> [1, N_CANDIDATES]
        right = touch_scene(env.env).right
        for stream, x in logits.items():
            hits[stream] += int(x.argmax(1).item() == right)
    env.close()
    return {stream: 100 * n / episodes for stream, n in hits.items()}


def last_logged(logs: list[Path], metric: str) -> float | None:
    """The last value of ``metric`` in lerobot-train's log lines (its average over the last log window)."""
    values = [m.group(1) for log in logs for m in re.finditer(rf"\b{metric}:(\S+)", log.read_text())]
    return float(values[-1]) if values else None


def beside_untaught(taught: dict, untaught: dict) -> tuple[dict, list[str]]:
    """The published table's rows (row -> variant -> result) and variant names in order: every row trained
    here (one per recording and untaught variant in ``taught``), each taught variant after its untaught
    twin where memory_vs_none's results (``untaught``) have one for the same row."""
    names = list(dict.fromkeys(n for variants in taught.values() for n in variants))
    names = list(dict.fromkeys(n for name in names for n in (name.split(TAUGHT)[0], name)))
    rows = {
        row: {n: untaught[row][n] for n in names if n in untaught.get(row, {})} | variants
        for row, variants in taught.items()
    }
    return rows, names


def main() -> None:
    parser = study_parser(str(Path(__file__).parent), __doc__, "outputs/mikasa_cue_target", 3000)
    parser.add_argument(
        "--demonstrations",
        type=Path,
        default=Path("outputs/mikasa_dart"),
        help="memory_vs_none's --output: its recording is reused (recorded there if missing)",
    )
    parser.add_argument(
        "--cue-weight", type=float, default=1.0, help="the weight of the heads' cross-entropies"
    )
    parser.add_argument(
        "--cue-warmup-steps",
        type=int,
        default=0,
        help="first steps (of --steps) on which the heads' cross-entropies are the whole loss",
    )
    parser.add_argument("--vision-lr", type=float, default=1e-4)
    parser.add_argument(
        "--llm-lr", type=float, default=None, help="the LLM's own lr (--policy.llm_lr; default: the lr)"
    )
    parser.add_argument(
        "--far-seed-episodes", type=int, default=50, help=f"also evaluate from seed {FAR_SEED:,}; 0 = skip"
    )
    parser.add_argument(
        "--held-out-episodes", type=int, default=120, help="cue frames on which the trained heads are scored"
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads of lerobot-train")
    parser.add_argument(
        "--seed",
        type=int,
        default=SETTINGS.seed,
        help="lerobot-train's seed (the initialisation and the batches' draw); rows at another are named so",
    )
    parser.add_argument(
        "--untaught",
        default=UNTAUGHT,
        choices=[name for name, (memory_type, _) in VARIANTS.items() if memory_type != "none"],
        help="memory_vs_none's variant that the cue target is added to",
    )
    add_recording_arguments(parser)
    args = parser.parse_args()
    recordings = Study(args.demonstrations, args.results, "memory_vs_none")
    recording = demonstrations(recordings, TASK, CAMERA, args)
    dataset = recording.path
    key = row_key(TASK, CAMERA, args.vision_lr, recording.merged)
    untaught_file = args.results / "memory_vs_none.json"
    untaught_rows = json.loads(untaught_file.read_text()) if untaught_file.exists() else {}
    study = Study(args.output, args.results, "cue_target")
    labels_file = labels(study, recording)
    name = f"{args.untaught}{TAUGHT}{args.cue_weight:g}"
    name += f" + heads alone {args.cue_warmup_steps}" if args.cue_warmup_steps else ""
    name += f" + llm lr {args.llm_lr:g}" if args.llm_lr is not None else ""
    name += f" + seed {args.seed}" if args.seed != SETTINGS.seed else ""
    overrides = {
        "image_key": f"{OBS_IMAGES}.{CAMERA}",
        "vision_lr": f"{args.vision_lr:g}",
        "type": CUE_TARGET_TYPE,
        "cue_labels": str(labels_file.resolve()),
        "cue_weight": f"{args.cue_weight:g}",
        "cue_warmup_steps": str(args.cue_warmup_steps),
    } | ({} if args.llm_lr is None else {"llm_lr": f"{args.llm_lr:g}"})
    settings = replace(variant_settings(args.untaught, args.steps, args.threads, overrides), seed=args.seed)

    def run() -> dict:
        cli = [sys.executable, "-m", "benchmarks.mikasa.cue_target.lerobot_train"]
        checkpoint = study.checkpoint(dataset, f"{key} {name}", settings, cli)
        plain = plain_checkpoint(checkpoint, checkpoint.with_name("plain_model"))
        tag = run_tag(checkpoint)
        logs = sorted(args.output.glob(f"train_{tag}*.log"))
        row = evaluate_seed_sets(
            plain,
            TASK,
            args.output / f"eval_{tag}",
            (args.eval_episodes, args.far_seed_episodes),
            study.clock,
            args.threads,
            wrist_camera=True,
        )
        row |= {
            "train_steps": settings.steps,
            "cue_weight": args.cue_weight,
            "cue_warmup_steps": args.cue_warmup_steps,
            "cue loss, last log window": last_logged(logs, "cue_loss"),
            **{
                f"cue accuracy, {stream}, last log window": last_logged(logs, f"cue_accuracy_{stream}")
                for stream in CUE_STREAMS
            },
            f"cue accuracy, {args.held_out_episodes} held-out cue frames from seed {HELD_OUT_SEED}": (
                held_out_accuracy(checkpoint, args.held_out_episodes)
            ),
            "plain checkpoint": str(plain),
        }
        return row

    taught = study.variant(key, name, run=run)
    if args.untaught not in untaught_rows.get(key, {}):
        print(
            f"(no untaught row {key!r} / {args.untaught!r} in {untaught_file} to show beside it: python -m "
            f"benchmarks.mikasa.memory_vs_none with the same demonstrations and --variants {args.untaught!r})"
        )
    rows, names = beside_untaught(study.results, untaught_rows)
    study.publish(table(rows, recordings.results.get("experts", {}), names=names))
    accuracy = {stream: taught[f"cue accuracy, {stream}, last log window"] for stream in CUE_STREAMS}
    print(f"the cue heads, last log window: accuracy {accuracy}, loss {taught['cue loss, last log window']}")


if __name__ == "__main__":
    main()
