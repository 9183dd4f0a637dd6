"""The paper's memory ablations (its Table 5) on the CPU memory suite, through lerobot-train / lerobot-eval.

Each variant trains the tiny preset on the same recorded demonstrations and is evaluated on the same
unseen episodes; the table lists success rates side by side with the base configuration. Variants:
memory type (both / cognitive / perceptual / none), fusion (gate / add), consolidation (merge / fifo
with a bank shorter than the episode's model calls) and the timestep encoding (on / off).

    python -m benchmarks.memory_suite.ablations [--task ShellGame] [--steps 2000] [--output outputs/ablations]

Not part of CI (about 10 CPU-minutes per variant).
"""

from __future__ import annotations

from benchmarks.harness import study_parser
from benchmarks.study import Study, TrainSettings, evaluate, interval_cell, pooled
from lerobot_policy_memoryvla.envs import MemorySuiteEnv
from lerobot_policy_memoryvla.envs.memory_suite import TASKS, check_no_chunk_leak

# name -> memory_type and policy overrides on top of the base (memory both, gate, merge, timestep encoding on).
VARIANTS: dict[str, tuple[str, dict[str, str]]] = {
    "base (both, gate, merge, TE)": ("both", {}),
    "memory: cognitive only": ("cognitive", {}),
    "memory: perceptual only": ("perceptual", {}),
    "memory: none": ("none", {}),
    "fusion: add": ("both", {"memory_fusion": "add"}),
    "timestep encoding: off": ("both", {"memory_timestep_encoding": "false"}),
    # An episode makes ~5 model calls, so at inference a bank of L=2 consolidates before the decision; in
    # training the burn-in (3 frames) and the window (3) overflow it and merge the same way.
    "L=2, consolidation: merge": ("both", {"memory_length": "2"}),
    "L=2, consolidation: fifo": ("both", {"memory_length": "2", "memory_consolidation": "fifo"}),
}


def main() -> None:
    defaults = TrainSettings()
    parser = study_parser(__file__, __doc__, "outputs/ablations", defaults.steps)
    parser.add_argument("--task", default="ShellGame", choices=sorted(TASKS))
    parser.add_argument("--only", action="append", help="run only these variants (by name)")
    args = parser.parse_args()
    env = MemorySuiteEnv(task=args.task)
    check_no_chunk_leak(env.settings, defaults.chunk_size)
    study = Study(args.output, args.results, "ablations")
    dataset = study.dataset(env, args.episodes)
    for name, (memory_type, overrides) in VARIANTS.items():
        if args.only and name not in args.only:
            continue
        settings = TrainSettings(
            steps=args.steps, policy_overrides={**defaults.policy_overrides, **overrides}
        ).with_memory_type(memory_type)

        def run(name=name, settings=settings, overrides=overrides, memory_type=memory_type) -> dict:
            checkpoint = study.checkpoint(dataset, name, settings)
            output = args.output / f"eval_{checkpoint.parents[2].name}"
            overall = evaluate(checkpoint, env, output, study.clock, args.eval_episodes)
            return {"memory_type": memory_type, "overrides": overrides, **pooled([overall])}

        study.variant("variants", name, run=run)

    chance = 100 * env.make_env(args.task).unwrapped.chance
    variants = study.results.get("variants", {})
    base = variants.get("base (both, gate, merge, TE)", {}).get("success")
    lines = [
        f"{args.task}, {args.eval_episodes} evaluation episodes per variant, chance {chance:.1f}%",
        "",
        "| variant | success (95% interval) | vs base |",
        "|---|---|---|",
    ]
    for name, result in variants.items():
        delta = "" if base is None else f"{result['success'] - base:+.1f}"
        lines.append(f"| {name} | {interval_cell(result)} | {delta} |")
    study.publish("\n".join(lines))


if __name__ == "__main__":
    main()
