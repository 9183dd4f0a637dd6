"""What memory costs per model call, side by side in one run.

* tiny preset: a whole model call (VLM + memory step + DDIM sampling) with the PCMB (bank full) against
  the same weights with memory_type=none;
* the paper's dimensions after the VLM (L 16, 256 perceptual tokens x 256, cognitive 4096, DiT-L, DDIM 10,
  CFG 1.5), the VLM replaced by fixed tokens of the right shapes: the memory step against the action
  expert, in time and in FLOPs (torch's FLOP counter); the VLM's FLOPs by formula (2 x parameters x
  tokens, from the paper preset's parameter counts on the meta device); the bytes a full bank adds per
  env row. Targets: memory <= 3% of memory + action expert, <= 1% of a full call, < 100 MB per env row.

    python -m benchmarks.performance.memory_overhead [--device cuda --dtype bfloat16] [--batch 1]
"""

from __future__ import annotations

import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.harness import autocast, config, observation, parser, policy, report, seconds, without_memory
from lerobot_policy_memoryvla.action_expert import ActionExpert
from lerobot_policy_memoryvla.memory import PerceptualCognitiveMemory
from lerobot_policy_memoryvla.summary import build_meta_model, component_counts

PROMPT_TOKENS = 24  # BOS + a LIBERO-style instruction in the Prismatic prompt + EOS


def flops(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


def full_bank(memory, batch: int, device: str, num_tokens: int, p_dim: int, c_dim: int):
    state = memory.empty_state(batch, device=device)
    for step in range(
        memory.cognitive_stream.memory_length + 1
    ):  # one past L: consolidation on every later call
        p, c = (
            torch.randn(batch, num_tokens, p_dim, device=device),
            torch.randn(batch, 1, c_dim, device=device),
        )
        _, _, state = memory.step(state, p, c, torch.full((batch,), float(step), device=device))
    return state


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--batch", type=int, default=1, help="env rows per call")
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    dev, rows = args.device, []

    # Tiny preset: whole calls, same weights with and without memory.
    with_memory = policy("tiny", dev)
    no_memory = without_memory(with_memory)
    inputs = observation(with_memory.config, args.batch, dev, PROMPT_TOKENS)
    timings = {}
    for name, pol in (("with memory", with_memory), ("without memory", no_memory)):
        with torch.inference_mode(), autocast(args):
            for _ in range(pol.config.memory_length + 1):  # bank full
                pol.predict_action_chunk(inputs)
            timings[name] = seconds(lambda pol=pol: pol.predict_action_chunk(inputs), 20 * args.repeats, dev)
        rows.append(
            {"scale": "tiny, whole call", "part": name, "ms per call": 1e3 * timings[name], "GFLOP": ""}
        )
    tiny_ratio = timings["with memory"] / timings["without memory"]

    # Paper dimensions after the VLM.
    cfg = config("paper", dev)
    counts = component_counts(build_meta_model(cfg))
    torch.manual_seed(0)
    memory = PerceptualCognitiveMemory.from_config(cfg, 256).to(dev).eval()
    expert = ActionExpert.from_config(cfg).to(dev).eval()
    B, d_p, d_c = args.batch, cfg.perceptual_dim, cfg.cognitive_dim
    with torch.inference_mode(), autocast(args):
        state = full_bank(memory, B, dev, 256, d_p, d_c)
        p_tokens, c_token = torch.randn(B, 256, d_p, device=dev), torch.randn(B, 1, d_c, device=dev)
        t = torch.full((B,), 100.0, device=dev)

        def memory_step():
            return memory.step(state, p_tokens, c_token, t)

        def sample():
            return expert.sample(
                p_tokens, c_token, num_inference_steps=cfg.num_inference_steps, cfg_scale=cfg.cfg_scale
            )

        t_memory = seconds(memory_step, 5 * args.repeats, dev)
        t_expert = seconds(sample, args.repeats, dev)
        f_memory, f_expert = flops(memory_step), flops(sample)
    llm_tokens = 1 + 256 + PROMPT_TOKENS
    f_vlm = (
        2
        * ((counts["dino"] + counts["siglip"]) * 256 + counts["projector"] * 256 + counts["llm"] * llm_tokens)
        * B
        + 2 * counts["se_compression"] * 256 * B
    )
    share_time = t_memory / (t_memory + t_expert)
    share_flops = f_memory / (f_memory + f_expert)
    rate = f_expert / t_expert  # FLOP/s the action expert reached: the VLM's time is estimated at this rate
    full_call_share = t_memory / (t_memory + t_expert + f_vlm / rate)
    bank_bytes = sum(v.numel() * v.element_size() for v in state.state_dict().values()) / B
    rows += [
        {"scale": "paper, after the VLM", "part": "memory step (both streams, full bank)", "ms per call": 1e3 * t_memory,
         "GFLOP": f_memory / 1e9},
        {"scale": "paper, after the VLM", "part": f"action expert (DiT-L, DDIM {cfg.num_inference_steps}, CFG {cfg.cfg_scale})",
         "ms per call": 1e3 * t_expert, "GFLOP": f_expert / 1e9},
        {"scale": "paper", "part": "VLM (2 x params x tokens)", "ms per call": "", "GFLOP": f_vlm / 1e9},
    ]  # fmt: skip
    report(
        __file__,
        args,
        rows,
        tiny_with_over_without=tiny_ratio,
        paper_memory_share_of_memory_plus_expert_time=share_time,
        paper_memory_share_of_memory_plus_expert_flops=share_flops,
        paper_memory_share_of_full_call_flops=f_memory / (f_memory + f_expert + f_vlm),
        paper_memory_share_of_full_call_time_estimated=full_call_share,
        paper_bank_mib_per_env_row=bank_bytes / 2**20,
        targets_met=bool(share_time <= 0.03 and full_call_share <= 0.01 and bank_bytes < 100e6),
    )


if __name__ == "__main__":
    main()
