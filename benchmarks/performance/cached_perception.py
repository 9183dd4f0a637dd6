"""What computing the perception attention's keys and values once per call saves, side by side in one run.

The action expert's sampler (``ActionExpert.sample``) projects the fused perceptual tokens to every DiT
block's keys and values once per model call and shares them across its DDIM steps and both guidance
branches. Before, each of the 20 DiT passes of a call (10 steps x 2 branches) projected them again; this
benchmark runs that loop too (``recomputing``: the same network, the keys and values projected per pass
for the doubled batch) and reports, for one model call:

* the FLOPs of both at the paper's sizes (DiT-L, 256 perceptual tokens of 256 channels, cognitive 4096,
  DDIM 10, CFG 1.5), counted by torch's FLOP counter (one call each, run on the CPU);
* their wall time, alternated over the repeats, at the ``tiny``, ``small`` and ``paper`` presets' DiTs
  (fp32 on the CPU here), and the largest difference between their chunks for the same noise.

    python -m benchmarks.performance.cached_perception [--device cuda --dtype bfloat16] [--repeats 5]
"""

from __future__ import annotations

import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.harness import autocast, config, parser, report, sync
from lerobot_policy_memoryvla.action_expert import ActionExpert


def recomputing(expert: ActionExpert, p, c, noise, steps: int, cfg_scale: float):
    """The sampler as it was: every DiT pass projects the perceptual tokens of the doubled batch again."""
    x, B = noise.float(), p.shape[0]
    cognition = torch.cat([c[:, 0], c[:, 0]])
    perception = torch.cat([p, p])
    drop = torch.arange(2 * B, device=p.device) >= B
    expert.sampler.set_timesteps(steps, device=p.device)
    for t in expert.sampler.timesteps:
        # the tokens themselves: each block projects them in its forward, at every pass, for both branches
        eps = expert.net(torch.cat([x, x]), t.expand(2 * B), cognition, perception, drop).float()
        eps_c, eps_u = eps.chunk(2)
        x = expert.sampler.step(eps_u + cfg_scale * (eps_c - eps_u), t, x).prev_sample
    return x


def cached(expert: ActionExpert, p, c, noise, steps: int, cfg_scale: float):
    return expert.sample(p, c, num_inference_steps=steps, cfg_scale=cfg_scale, noise=noise)


def inputs(cfg, batch: int, device):
    g = torch.Generator(device="cpu").manual_seed(0)
    p = torch.randn(batch, 256, cfg.perceptual_dim, generator=g).to(device)
    c = torch.randn(batch, 1, cfg.cognitive_dim, generator=g).to(device)
    noise = torch.randn(batch, cfg.chunk_size, cfg.action_dim, generator=g).to(device)
    return p, c, noise


def flops(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--batch", type=int, default=1, help="env rows per call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--presets", default="tiny,small,paper", help="the DiT sizes timed side by side")
    args = p.parse_args()
    rows, summary = [], {}

    # FLOPs at the paper's sizes (the diffusers sampler indexes its schedule by the step, which the meta
    # device cannot, so one call of each runs: seconds on a CPU).
    cfg = config("paper", args.device)
    expert = ActionExpert.from_config(cfg).to(args.device).eval()
    paper_inputs = inputs(cfg, args.batch, args.device)
    steps, scale = cfg.num_inference_steps, cfg.cfg_scale
    with torch.no_grad(), autocast(args):
        before = flops(lambda: recomputing(expert, *paper_inputs, steps, scale))
        after = flops(lambda: cached(expert, *paper_inputs, steps, scale))
    del expert
    rows.append({"scale": "paper (DiT-L), FLOPs", "recomputing": before / 1e9, "cached": after / 1e9,
                 "cached / recomputing": after / before, "unit": "GFLOP per call"})  # fmt: skip
    summary["paper_gflop_per_call_recomputing"] = before / 1e9
    summary["paper_gflop_per_call_cached"] = after / 1e9

    # Wall time side by side, and the chunks of both for the same noise.
    for preset in args.presets.split(","):
        cfg = config(preset, args.device)
        torch.manual_seed(0)
        expert = ActionExpert.from_config(cfg).to(args.device).eval()
        for block in expert.net.blocks:  # perception attention and output start at zero: give them weights
            torch.nn.init.normal_(block.perception_attention.out_proj.weight, std=0.02)
        torch.nn.init.normal_(expert.net.final_layer.linear.weight, std=0.02)
        xs = inputs(cfg, args.batch, args.device)
        times = {"recomputing": [], "cached": []}
        with torch.no_grad(), autocast(args):
            chunks = {name: fn(expert, *xs, steps, scale) for name, fn in (("recomputing", recomputing),
                                                                           ("cached", cached))}  # fmt: skip
            for _ in range(args.repeats):  # alternated, so that both see the same machine
                for name, fn in (("recomputing", recomputing), ("cached", cached)):
                    sync(args.device)
                    start = time.perf_counter()
                    fn(expert, *xs, steps, scale)
                    sync(args.device)
                    times[name].append(time.perf_counter() - start)
        best = {name: min(values) for name, values in times.items()}
        difference = (chunks["cached"] - chunks["recomputing"]).abs().max().item()
        rows.append({"scale": f"{preset} (DiT {cfg.dit_depth} x {cfg.dit_hidden_size}), wall time",
                     "recomputing": 1e3 * best["recomputing"], "cached": 1e3 * best["cached"],
                     "cached / recomputing": best["cached"] / best["recomputing"],
                     "unit": "ms per call (best of repeats)"})  # fmt: skip
        summary[f"{preset}_wall_ratio"] = best["cached"] / best["recomputing"]
        summary[f"{preset}_max_action_difference"] = difference
    report(__file__, args, rows, **summary)


if __name__ == "__main__":
    main()
