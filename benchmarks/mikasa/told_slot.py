"""Does this preset choose the right mug when it is told which? ShellGameTouch-VLA-v0 with the answer in words.

Records the scripted expert's demonstrations with each episode's instruction replaced by its answer
("Touch the left cup.": the mug that hides the ball; the official instruction and the answer together
would not fit the ``cpu`` preset's 112-token prompt, whose end would be cut), lerobot-trains the ``cpu``
preset on them with ``memory_vs_none``'s settings (the hand camera and ``--vision-lr 1e-4`` by default: the
setting at which that table's policies reach a mug most often), once per variant of ``memory_vs_none``
(``--variants``; ``memory_type=none`` by default), and rolls each checkpoint out in-process from the
benchmark's seed with the same words (lerobot-eval gives a policy the env's own instruction only). Every
frame names the right mug, so nothing needs remembering: the policy without memory bounds what a perfect
memory of the cue could give this preset, camera, data and budget, and the breakdown says whether the
choice or the reaching fails. A variant with memory, told the same, measures what the memory machinery
itself costs or adds (its bank holds nothing that the words do not say). Each checkpoint is then rolled out
told a wrong mug (the next one along): a policy that goes where it is told moves its successes to "wrong
target"; and told the right mug again on ``memory_vs_none``'s far seeds (a second seed set for the bound).
Last, at the first call once actions act, each episode's frame is given with each of the three
answers (``instruction_effect``, with a fresh bank): does the VLM's cognitive token name the told mug, and
do the first call's actions head for it?

    python -m benchmarks.mikasa.told_slot [--variants "no memory,memory"] [--camera wrist] [--vision-lr 1e-4]
        [--steps 3000] [--eval-episodes 100] [--far-seed-episodes 50] [--output outputs/mikasa_told]
        [--told-from outputs/mikasa_dart/data_... --labels outputs/mikasa_cue_target/cue_labels_....json]

``--told-from`` takes the demonstrations instead from a recording of ``memory_vs_none``'s (the same expert,
noise and cameras; e.g. its merge of 400) and tells each episode its answer from ``cue_target``'s label file
of it, rather than recording them again.

Needs ``make mikasa``. Not part of CI: about 25 min of recording, 45-60 of training (one thread) and about
10 per 100 evaluation episodes on a 2-core CPU. A dataset, checkpoint or rollout already in ``--output`` is
reused; for a result not yet there, a checkpoint trained for fewer than ``--steps`` is trained on to them
(``lerobot-train --resume``). Each result keeps the steps it was measured at.
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from lerobot.datasets.dataset_tools import modify_tasks
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import OBS_IMAGES

from benchmarks.harness import load_checkpoint, play_episode, policy_batch, study_parser
from benchmarks.mikasa.cue_probe import cue_tokens, ridge_hits
from benchmarks.mikasa.memory_vs_none import (
    ACTION_NOISE,
    CAMERAS,
    EVAL_SEED,
    FAR_SEED,
    RECORD_SEED,
    VARIANTS,
    row_key,
    variant_settings,
)
from lerobot_policy_memoryvla.envs import MikasaEnv
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.envs.mikasa.env_config import OUTCOMES
from lerobot_policy_memoryvla.envs.mikasa.experts import touch_scene
from lerobot_policy_memoryvla.experiment import Study, interval_cell, slug, wilson_interval

TASK = "ShellGameTouch-VLA-v0"
# ShellGameTouch's mugs by its own names (mug_left, mug_center, mug_right), indexed by cup_with_ball_number
SLOTS = ("left", "middle", "right")
PAIRS = tuple(combinations(range(len(SLOTS)), 2))  # every two answers, for how far apart they lie
# the rollouts: the instruction names the mug `shift` places along from the one that hides the ball
TOLD = {"told the right mug": 0, "told a wrong mug": 1}
FAR = "told the right mug, far seeds"  # the right mug's rollout from memory_vs_none's far seeds


def told(slot: int) -> str:
    """The instruction that answers the task: which mug (an index into SLOTS) to touch."""
    if not 0 <= slot < len(SLOTS):
        raise ValueError(f"slot must index SLOTS {SLOTS}; got {slot}")
    return f"Touch the {SLOTS[slot]} cup."


class ToldTheSlot(gym.Wrapper):
    """A ShellGameTouch env whose instruction, once reset, names a mug: the one that hides the ball
    (``shift`` 0) or the one ``shift`` places along from it."""

    def __init__(self, env: gym.Env, shift: int = 0):
        super().__init__(env)
        self.shift = shift

    def task_description(self) -> str:
        slot = (touch_scene(self.env).right + self.shift) % len(SLOTS)
        return told(slot)


@dataclass
class ToldSlotMikasaEnv(MikasaEnv):
    """``MikasaEnv`` whose envs name the right mug in their instruction (for the recorder)."""

    def make_env(self, task: str) -> ToldTheSlot:
        return ToldTheSlot(super().make_env(task))


def told_recording(recording: Path, labels: Path, target: Path) -> Path:
    """``recording`` (expert demonstrations of TASK) copied to ``target``, each episode's instruction replaced
    by its answer, the right mug by episode index from ``labels`` (``cue_target``'s label file of it).
    Written once; returns ``target``."""
    if (target / "meta" / "info.json").exists():
        return target
    slots = json.loads(labels.read_text())["slots"]
    episodes = LeRobotDataset(f"local/{recording.name}", root=recording).meta.total_episodes
    if len(slots) != episodes:
        raise ValueError(f"{labels} labels {len(slots)} episodes; {recording} has {episodes}")
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    shutil.copytree(recording, partial)
    dataset = LeRobotDataset(f"local/{target.name}", root=partial)
    modify_tasks(dataset, episode_tasks={episode: told(slot) for episode, slot in enumerate(slots)})
    partial.rename(target)
    return target


def roll_out(checkpoint: Path, outcome_log: Path, episodes: int, first_seed: int, shift: int) -> dict:
    """``checkpoint`` on ``episodes`` episodes from ``first_seed``, told the mug ``shift`` places along from
    the right one, as lerobot-eval runs a policy (one env, ``select_action``, the episode ending at
    success): success with its interval and the outcome shares."""
    policy, pre, post = load_checkpoint(checkpoint)
    outcome_log.unlink(missing_ok=True)
    env = ToldTheSlot(make_mikasa_env(TASK, wrist_camera=True, outcome_log=str(outcome_log)), shift)
    for seed in range(first_seed, first_seed + episodes):
        torch.manual_seed(seed)  # the diffusion noise, per episode: a rerun gives the same outcomes
        observation, _ = env.reset(seed=seed)
        policy.reset()
        play_episode(policy, pre, post, env, observation, env.task_description())
    env.close()
    lines = [json.loads(line) for line in outcome_log.read_text().splitlines()]
    successes, outcomes = sum(line["success"] for line in lines), Counter(line["outcome"] for line in lines)
    return {
        "success": 100 * successes / len(lines),
        "interval": wilson_interval(successes, len(lines)),
        "episodes": len(lines),
        "seed": first_seed,
        "outcomes": {key: 100 * outcomes[key] / len(lines) for key in OUTCOMES},
    }


def first_call_move(policy, post, batch: dict, noise_seed: int) -> np.ndarray:
    """The horizontal translation [2] that a fresh policy's first call commands over its n_action_steps
    actions (pd_ee_delta_pose: world-aligned deltas), its diffusion noise drawn from ``noise_seed``."""
    policy.reset()
    torch.manual_seed(noise_seed)
    with torch.inference_mode():
        actions = [post(policy.select_action(batch))[0] for _ in range(policy.config.n_action_steps)]
    return torch.stack(actions)[:, :2].sum(0).numpy()  # [n_action_steps, 7] -> x, y summed


def instruction_effect(checkpoint: Path, episodes: int, first_seed: int) -> dict:
    """What the told mug changes, at the first step whose actions act (the arm held still through the cue):
    the same frame is given with each of the three answers. Scores, over ``episodes`` episodes:
    the told mug named by a ridge probe of the cognitive token (fitted on the first 2/3 of the episodes, all
    three answers each; chance 33%); how far apart the three answers' cognitive tokens lie, over how far the
    same answer's lie in two successive episodes; whether the first call's horizontal move heads for the
    told mug (the closest of the three in angle from the TCP; chance about 33%); and how far that move
    shifts between answers, over how far it shifts between two noise draws for the same answer."""
    policy, pre, post = load_checkpoint(checkpoint)
    env = make_mikasa_env(TASK, wrist_camera=True)
    tokens, heads, answer_shift, noise_shift = [], [], [], []
    for seed in range(first_seed, first_seed + episodes):
        observation, _ = env.reset(seed=seed)
        for _ in range(touch_scene(env).acts_from):  # the cue: actions do nothing until acts_from
            observation, *_ = env.step(np.zeros(env.action_space.shape, np.float32))
        scene = touch_scene(env)
        to_mugs = np.stack([scene.candidates[i][:2] - scene.tcp[:2] for i in range(len(SLOTS))])  # [3, 2]
        to_mugs /= np.linalg.norm(to_mugs, axis=1, keepdims=True)
        batches = [policy_batch([observation], [told(k)], pre) for k in range(len(SLOTS))]
        tokens.append([cue_tokens(policy, batch)["cognitive token"] for batch in batches])  # 3 x [d_c]
        moves = np.stack([first_call_move(policy, post, batch, noise_seed=seed) for batch in batches])
        heads += [int((to_mugs @ move).argmax()) == k for k, move in enumerate(moves)]
        answer_shift.append(np.mean([np.linalg.norm(moves[i] - moves[j]) for i, j in PAIRS]))
        again = first_call_move(policy, post, batches[0], noise_seed=seed + 1)
        noise_shift.append(np.linalg.norm(moves[0] - again))
    env.close()
    c = np.array(tokens, dtype=np.float64)  # [episodes, 3, d_c]
    n_train = 2 * episodes // 3
    between_answers = np.mean([np.linalg.norm(c[:, i] - c[:, j], axis=1).mean() for i, j in PAIRS])
    between_episodes = np.linalg.norm(c[1:] - c[:-1], axis=2).mean()
    hits = ridge_hits(c.reshape(-1, c.shape[2]), np.tile(np.arange(len(SLOTS)), episodes), 3 * n_train)
    return {
        "episodes": episodes,
        "seed": first_seed,
        "cognitive token names the told mug": 100 * float(hits.mean()),
        "cognitive token: answers apart / episodes apart": float(between_answers / between_episodes),
        "first call heads for the told mug": 100 * float(np.mean(heads)),
        "first call's move: answers apart / noise draws apart": float(
            np.mean(answer_shift) / np.mean(noise_shift)
        ),
    }


def table(rows: dict) -> str:
    lines = [
        "| policy | training steps | rollout | success (95% interval) | episodes | right target, not held "
        "| wrong target | none reached |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for variant, rollouts in rows.items():
        for name, r in rollouts.items():
            o = r["outcomes"]
            lines.append(
                f"| {variant} | {r['train_steps']:,} | {name} | {interval_cell(r)} | {r['episodes']} | "
                f"{o['right target not held']:.1f}% | {o['wrong target']:.1f}% | {o['none reached']:.1f}% |"
            )
    return "\n".join(lines)


def main() -> None:
    parser = study_parser(__file__, __doc__, "outputs/mikasa_told", 3000)
    parser.add_argument("--camera", default="wrist", choices=CAMERAS, help="the camera the policy reads")
    parser.add_argument("--vision-lr", type=float, default=1e-4, help="the vision backbones' lr")
    parser.add_argument("--threads", type=int, default=None, help="torch threads of lerobot-train")
    parser.add_argument(
        "--variants", default="no memory", help=f"comma-separated, of {list(VARIANTS)}: the policies told"
    )
    parser.add_argument("--name", default="told_slot", help="results/<name>.{json,md}")
    parser.add_argument("--effect-episodes", type=int, default=60, help="episodes of instruction_effect")
    parser.add_argument(
        "--far-seed-episodes",
        type=int,
        default=50,
        help=f"also roll out told the right mug from seed {FAR_SEED:,}; 0 = skip",
    )
    parser.add_argument(
        "--told-from", type=Path, default=None, help="a recording of memory_vs_none's to tell, not record"
    )
    parser.add_argument("--labels", type=Path, default=None, help="--told-from's label file (cue_target's)")
    args = parser.parse_args()
    if (args.told_from is None) != (args.labels is None):
        raise ValueError("--told-from and --labels go together (a recording and cue_target's labels of it)")
    study = Study(args.output, args.results, args.name)
    if args.told_from is None:
        key = f"{row_key(TASK, args.camera, args.vision_lr)}, told the slot"
        dataset = study.dataset(
            ToldSlotMikasaEnv(task=TASK, end_on_success=False, wrist_camera=args.camera == "wrist"),
            args.episodes,
            seed=RECORD_SEED,
            name=key,
            action_noise=ACTION_NOISE,
        )
    else:
        episodes = LeRobotDataset(f"local/{args.told_from.name}", root=args.told_from).meta.total_episodes
        key = f"{row_key(TASK, args.camera, args.vision_lr, episodes)}, told the slot"
        dataset = told_recording(args.told_from, args.labels, args.output / f"data_{slug(key)}")
    effect_key = f"{key}, instruction effect"
    row_overrides = {"image_key": f"{OBS_IMAGES}.{args.camera}", "vision_lr": f"{args.vision_lr:g}"}
    for variant in [v.strip() for v in args.variants.split(",")]:
        settings = variant_settings(variant, args.steps, args.threads, row_overrides)
        run_name = f"{key} {variant}"

        # trained (or resumed) only for a result not yet there, as memory_vs_none does; each result
        # keeps the steps of the checkpoint it measured
        def checkpoint(name=run_name, settings=settings) -> Path:
            return study.checkpoint(dataset, name, settings)

        tag = slug(run_name)
        # name -> roll_out's (episodes, first seed, shift), and its outcome log's name
        rollouts = {
            name: ((args.eval_episodes, EVAL_SEED, shift), f"shift_{shift}") for name, shift in TOLD.items()
        }
        if args.far_seed_episodes:
            right = TOLD["told the right mug"]
            rollouts[FAR] = ((args.far_seed_episodes, FAR_SEED, right), f"shift_{right}_far")
        for name, (arguments, log_name) in rollouts.items():
            log = args.output / f"rollout_{tag}_{log_name}_outcomes.jsonl"

            def rolled_out(c=checkpoint, log=log, arguments=arguments, steps=settings.steps) -> dict:
                return {**roll_out(c(), log, *arguments), "train_steps": steps}

            study.variant(key, variant, name, run=rolled_out)
        study.variant(
            effect_key,
            variant,
            run=lambda c=checkpoint, steps=settings.steps: {
                **instruction_effect(c(), args.effect_episodes, EVAL_SEED),
                "train_steps": steps,
            },
        )
    # every policy told so far, by VARIANTS' order (another process may have added one side by side)
    rows = {v: study.results[key][v] for v in VARIANTS if v in study.results.get(key, {})}
    effects = [
        f"- {variant}: "
        + "; ".join(
            f"{name} {value:.2f}"
            for name, value in effect.items()
            if name not in ("episodes", "seed", "train_steps")
        )
        + f" ({effect['episodes']} episodes, {effect['train_steps']:,} training steps)"
        for variant, effect in study.results.get(effect_key, {}).items()
    ]
    study.publish(
        table(rows)
        + f"\n\nThe told mug at the first call once actions act, a fresh bank (from seed {EVAL_SEED}):\n"
        + "\n".join(effects)
    )


if __name__ == "__main__":
    main()
