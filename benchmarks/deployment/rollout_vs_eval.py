"""Deploying a memory checkpoint the way a robot runs it: lerobot-rollout (sync and real-time chunking) on
the simulated arm against lerobot-eval in the gymnasium env, on the same ShellGame seeds.

1. The checkpoint: ``--checkpoint`` (e.g. the demo's memory run), or one trained here as the demo trains
   its memory variant (200 expert episodes, the tiny preset, a call every 4 steps, chunks of 8).
2. ``lerobot-eval --env.type=memory_suite`` on ``--episodes`` episodes from seed 100,000 (batch size 1).
3. ``lerobot-rollout --robot.type=memory_suite_arm --strategy.type=episodic`` on the same seeds, with
   ``--inference.type=sync`` and ``--inference.type=rtc`` (the machine's own inference latency), each
   episode recorded to a local ``rollout_*`` dataset; success from the arm's outcome log.
4. Real-time chunking with a simulated inference latency of ``--delays`` control steps, in process and
   deterministic: the policy is called whenever lerobot's ``ActionQueue`` holds ``--queue-threshold``
   actions or fewer, ``d`` queued actions execute while it infers, and the queue is merged as the RTC
   engine merges it. With prefix guidance (the LINEAR schedule, lerobot's default) and without it (the
   ZEROS schedule guides only the first ``d`` actions, which the merge drops). Reported: success, and the
   jump between consecutive executed actions where a new chunk takes over, against the steps within a
   chunk (mean of ||a_t - a_(t-1)|| over the normalised actions).

Writes results/rollout_vs_eval.{json,md}. Needs no simulator beyond the memory suite (CPU).

    python -m benchmarks.deployment.rollout_vs_eval [--checkpoint PATH] [--episodes 50] [--delays 3]
        [--output outputs/deployment]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.policies.factory import make_pre_post_processors
from lerobot.policies.rtc import ActionQueue, RTCConfig
from lerobot.policies.utils import prepare_observation_for_inference
from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

from benchmarks.harness import results_path, write_results
from benchmarks.study import (
    BIN,
    Clock,
    Study,
    TrainSettings,
    evaluate,
    interval_cell,
    run_cli,
    wilson_interval,
)
from lerobot_policy_memoryvla import MemoryVLAPolicy
from lerobot_policy_memoryvla.envs import MemorySuiteEnv
from lerobot_policy_memoryvla.envs.memory_suite import MemorySuiteArm, MemorySuiteArmConfig

TASK = "ShellGame"
SEED = 100_000
CAMERA = {"observation.images.front": "observation.image"}  # the arm's camera -> the checkpoint's key
FPS = 20
EPISODE_TIME = 2.5  # s: ShellGame's 40 steps at 20 Hz, and a margin for the ticks the model calls take


def checkpoint(args, clock: Clock) -> Path:
    """``--checkpoint``, or the demo's memory variant trained here (reused when there)."""
    if args.checkpoint is not None:
        return args.checkpoint
    study = Study(args.output, args.output, "study")
    data = study.dataset(MemorySuiteEnv(task=TASK), 200, name=TASK)
    return study.checkpoint(data, f"{TASK} memory", TrainSettings(steps=args.steps))


def outcomes(log: Path, episodes: int) -> dict:
    """Success over the first ``episodes`` finished scenes of an arm's outcome log."""
    lines = [json.loads(line) for line in log.read_text().splitlines()][:episodes]
    if len(lines) < episodes or not all(line["finished"] for line in lines):
        raise RuntimeError(f"{log}: {len(lines)} scenes, not all finished; lengthen --dataset.episode_time_s")
    successes = sum(line["success"] for line in lines)
    return {"success": 100 * successes / episodes, "interval": wilson_interval(successes, episodes),
            "episodes": episodes, "seeds": [line["seed"] for line in lines]}  # fmt: skip


def rollout(policy_path: Path, inference: str, output: Path, episodes: int, clock: Clock) -> dict:
    """lerobot-rollout's episodic strategy on the simulated arm, ``episodes`` scenes from SEED."""
    log = output.with_suffix(".jsonl")
    if not log.exists():
        rtc = (
            ["--inference.queue_threshold=4", "--inference.rtc.execution_horizon=8"]
            if inference == "rtc"
            else []
        )
        command = [
            str(BIN / "lerobot-rollout"), "--robot.type=memory_suite_arm", f"--robot.task={TASK}",
            f"--robot.seed={SEED}", f"--robot.outcome_log={log}.partial", f"--policy.path={policy_path}",
            "--policy.device=cpu", f"--rename_map={json.dumps(CAMERA)}", "--strategy.type=episodic",
            f"--inference.type={inference}", *rtc, f"--fps={FPS}",
            f"--dataset.repo_id=local/rollout_{output.name}", f"--dataset.root={output}",
            f"--dataset.num_episodes={episodes}", f"--dataset.episode_time_s={EPISODE_TIME}",
            "--dataset.reset_time_s=0", f"--dataset.single_task={task_instruction()}",
            "--dataset.push_to_hub=false", "--play_sounds=false", "--device=cpu",
        ]  # fmt: skip
        clock.log(f"lerobot-rollout --inference.type={inference}: {episodes} episodes -> {output}")
        run_cli(command, output.parent / f"{output.name}.log", clock, r"Recording episode \d+")
        Path(f"{log}.partial").rename(log)
    return outcomes(log, episodes)


def task_instruction() -> str:
    return MemorySuiteEnv(task=TASK).make_env(TASK).unwrapped.task_description()


def simulated_rtc(
    policy_path: Path, episodes: int, delay: int, schedule: str, threshold: int, log: Path
) -> dict:
    """Real-time chunking with a latency of ``delay`` control steps, in process (see the module doc); the
    arm's outcomes go to ``log``."""
    policy = MemoryVLAPolicy.from_pretrained(policy_path).eval()
    horizon = policy.config.chunk_size
    policy.config.rtc_config = RTCConfig(execution_horizon=horizon, prefix_attention_schedule=schedule)
    pre, post = make_pre_post_processors(
        policy.config, pretrained_path=str(policy_path),
        preprocessor_overrides={"rename_observations_processor": {"rename_map": CAMERA}},
    )  # fmt: skip
    log.unlink(missing_ok=True)
    arm = MemorySuiteArm(MemorySuiteArmConfig(task=TASK, seed=SEED, outcome_log=str(log)))
    features = hw_to_dataset_features(arm.observation_features, "observation")
    instruction, names = task_instruction(), list(arm.action_features)
    home = {name: 0.0 for name in arm.observation_features if name.endswith(".pos")}
    jumps, steps, stalls = [], [], 0
    arm.connect()
    try:
        for episode in range(episodes):
            torch.manual_seed(SEED + episode)  # the diffusion noise: a rerun gives the same outcomes
            policy.reset()
            queue = ActionQueue(policy.config.rtc_config)
            executed, boundaries = [], []
            for _ in range(200):  # far beyond the scene's 40 steps
                if arm.scene_done:
                    break
                if queue.qsize() <= threshold:
                    index, left_over = queue.get_action_index(), queue.get_left_over()
                    if left_over is not None:  # as the RTC engine hands it over: cut or zero-padded to H
                        pad = left_over.new_zeros(max(0, horizon - len(left_over)), left_over.shape[1])
                        left_over = torch.cat([left_over, pad])[:horizon]
                    frame = build_dataset_frame(features, arm.get_observation(), prefix="observation")
                    batch = pre(
                        prepare_observation_for_inference(frame, torch.device("cpu"), instruction, arm.name)
                    )
                    with torch.inference_mode():
                        chunk = policy.predict_action_chunk(
                            batch, inference_delay=delay, prev_chunk_left_over=left_over
                        )[0]
                    # the latency: `delay` queued actions execute while the model infers (none at the first call)
                    during = [queue.get() for _ in range(delay)] if left_over is not None else []
                    for action in during:
                        stalls += action is None
                        if action is not None:
                            executed.append(action)
                            arm.send_action(dict(zip(names, post(action[None])[0].tolist(), strict=True)))
                    queue.merge(chunk, chunk, delay if left_over is not None else 0, index)
                    boundaries.append(len(executed))  # the next executed action is the new chunk's
                    continue
                action = queue.get()
                executed.append(action)
                arm.send_action(dict(zip(names, post(action[None])[0].tolist(), strict=True)))
            moves = torch.stack(executed).diff(dim=0).norm(dim=-1)  # [n - 1]: step k -> k+1
            at = {b - 1 for b in boundaries[1:] if 0 < b < len(executed)}
            jumps += [moves[k].item() for k in at]
            steps += [moves[k].item() for k in range(len(moves)) if k not in at]
            arm.send_action(home)  # driven home: the arm logs the scene and starts the next
    finally:
        arm.disconnect()
    return outcomes(log, episodes) | {
        "delay": delay,
        "schedule": schedule,
        "jump at a new chunk": float(np.mean(jumps)),
        "step within a chunk": float(np.mean(steps)),
        "boundaries": len(jumps),
        "stalls": stalls,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", type=Path, default=None, help="a memory checkpoint of ShellGame")
    parser.add_argument("--output", type=Path, default=Path("outputs/deployment"))
    parser.add_argument("--steps", type=int, default=2000, help="training steps when no --checkpoint")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--delays", default="3", help="simulated inference latencies, control steps")
    parser.add_argument("--queue-threshold", type=int, default=4, help="call when the queue holds <= this")
    parser.add_argument("--json", type=Path, default=results_path(__file__))
    args = parser.parse_args()
    clock = Clock()
    args.output.mkdir(parents=True, exist_ok=True)
    policy_path = checkpoint(args, clock)
    rows = {}
    eval_dir = args.output / "eval"
    if not (eval_dir / "eval_info.json").exists():
        evaluate(
            policy_path, MemorySuiteEnv(task=TASK), eval_dir, clock, args.episodes, batch_size=1, seed=SEED
        )
    overall = json.loads((eval_dir / "eval_info.json").read_text())["overall"]
    successes = round(overall["pc_success"] * overall["n_episodes"] / 100)
    rows["lerobot-eval"] = {"success": overall["pc_success"], "interval": wilson_interval(successes, overall["n_episodes"]),
                            "episodes": overall["n_episodes"]}  # fmt: skip
    for inference in ("sync", "rtc"):
        rows[f"lerobot-rollout, {inference}"] = rollout(
            policy_path, inference, args.output / f"rollout_{inference}", args.episodes, clock
        )
    for delay in [int(d) for d in args.delays.split(",")]:
        for schedule, name in (("LINEAR", "prefix guidance"), ("ZEROS", "no guidance")):
            clock.log(f"simulated RTC, latency {delay} steps, {name}")
            started = time.time()
            log = args.output / f"simulated_rtc_{delay}_{schedule.lower()}.jsonl"
            rows[f"simulated RTC, latency {delay}, {name}"] = simulated_rtc(
                policy_path, args.episodes, delay, schedule, args.queue_threshold, log
            ) | {"seconds": time.time() - started}
    lines = [
        "| run | success (95% interval) | jump at a new chunk | step within a chunk |",
        "|---|---|---|---|",
    ]
    for name, row in rows.items():
        jump = f"{row['jump at a new chunk']:.3f}" if "jump at a new chunk" in row else "-"
        step = f"{row['step within a chunk']:.3f}" if "step within a chunk" in row else "-"
        lines.append(f"| {name} | {interval_cell(row)} | {jump} | {step} |")
    table = "\n".join(lines)
    print(table)
    write_results(args.json, {"checkpoint": str(policy_path), "task": TASK, "first_seed": SEED, "rows": rows})
    args.json.with_suffix(".md").write_text(table + "\n")


if __name__ == "__main__":
    main()
