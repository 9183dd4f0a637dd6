"""One policy serving N env rows in one batch against N single-row calls (the authors' inference serves one
env at a time), with per-row resets at different times. Target: N=8 >= 4x the actions/s of N=1 at the tiny
preset on the CPU.

    python -m benchmarks.performance.batched_envs [--preset tiny|small] [--steps 40] [--device cuda --dtype bfloat16]
"""

from __future__ import annotations

import copy
import time

import torch

from benchmarks.harness import autocast, observation, parser, policy, report, sync


def serve(pol, inputs, steps: int, device: str) -> float:
    """Actions per second of ``pol`` stepping all rows of ``inputs``; row (step mod N) restarts every 5 steps."""
    rows = inputs["observation.image"].shape[0]
    pol.reset()
    pol.select_action(inputs)  # warm-up and state allocation
    sync(device)
    start = time.perf_counter()
    for step in range(steps):
        if step % 5 == 4:
            pol.reset(env_ids=[step % rows])  # an episode ends in one env while the others go on
        pol.select_action(inputs)
    sync(device)
    return rows * steps / (time.perf_counter() - start)


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--rows", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    args = p.parse_args()
    pol = policy(args.preset, args.device, n_action_steps=1)  # a model call at every step
    rows = []
    with torch.inference_mode(), autocast(args):
        for n in args.rows:
            batched = serve(pol, observation(pol.config, n, args.device), args.steps, args.device)
            # N envs served one at a time, each with its own bank: N policies sharing one network.
            shells = [copy.copy(pol) for _ in range(n)]
            for shell in shells:
                shell.reset()  # a shallow copy's own rollout state: None, as after reset
            one = observation(pol.config, 1, args.device)
            start = time.perf_counter()
            steps = max(2, args.steps // n)
            for _ in range(steps):
                for shell in shells:
                    shell.select_action(one)
            sync(args.device)
            looped = n * steps / (time.perf_counter() - start)
            rows.append({
                "env rows N": n,
                "actions/s batched": batched,
                "actions/s N single-row calls": looped,
                "batched / single-row loop": batched / looped,
                "batched / N=1": batched / (rows[0]["actions/s batched"] if rows else batched),
            })  # fmt: skip
    at_8 = next((r["batched / N=1"] for r in rows if r["env rows N"] == 8), None)
    report(__file__, args, rows, preset=args.preset, speedup_n8_over_n1=at_8)


if __name__ == "__main__":
    main()
