"""Cost of a model call along one long episode: latency and process RSS at calls 10, 100, 1,000 and
10,000 (the bank is full and consolidates at every call after L). Targets: call-10,000 / call-10 <= 1.05,
RSS flat beyond the fixed bank.

The episode is run once, recording RSS and saving the episode state (banks and call counters) at each
checkpoint; the latency at each checkpoint is then measured from its saved state, the checkpoints taking
turns over several rounds, so that the machine's drift over minutes does not read as a trend.

    python -m benchmarks.performance.episode_length [--calls 10000] [--preset tiny] [--device cuda --dtype bfloat16]
"""

from __future__ import annotations

import time

import torch

from benchmarks.harness import autocast, observation, parser, policy, report, rss_mib, sync

CALLS_PER_TURN, ROUNDS = 50, 5


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--calls", type=int, default=10_000)
    args = p.parse_args()
    pol = policy(args.preset, args.device, n_action_steps=1)  # every select_action is a model call
    inputs = observation(pol.config, 1, args.device)
    checkpoints = [c for c in (10, 100, 1000, 10_000) if c <= args.calls]
    saved, rss, entries = {}, {}, {}
    with torch.inference_mode(), autocast(args):
        for call in range(1, args.calls + 1):
            pol.select_action(inputs)
            if call in checkpoints:
                saved[call] = {k: v.clone() for k, v in pol.episode_state().items()}
                rss[call], entries[call] = rss_mib(), int(pol.rollout.memory.perceptual.lengths.max())
        latencies = {c: [] for c in checkpoints}
        for _ in range(ROUNDS):
            for call in checkpoints:
                pol.load_episode_state(saved[call])
                for _ in range(CALLS_PER_TURN):
                    start = time.perf_counter()
                    pol.select_action(inputs)
                    sync(args.device)
                    latencies[call].append(time.perf_counter() - start)
    median = {c: sorted(v)[len(v) // 2] for c, v in latencies.items()}
    rows = [
        {"call": c, "ms per call (median)": 1e3 * median[c], "bank entries": entries[c], "RSS MiB": rss[c]}
        for c in checkpoints
    ]
    report(
        __file__,
        args,
        rows,
        preset=args.preset,
        latency_ratio_last_over_call_10=median[checkpoints[-1]] / median[checkpoints[0]],
        rss_growth_mib_from_call_100=rss[checkpoints[-1]] - rss[checkpoints[min(1, len(checkpoints) - 1)]],
    )


if __name__ == "__main__":
    main()
