"""Training throughput, from the video to the loss.

* cost per supervised frame: a training step (forward + backward) with a history window of 16 against
  memory_type=none with a window of 1, at equal supervised frames (1 window of 16 frames vs 16 windows of 1),
  timed at the tiny preset and counted in FLOPs at the paper's dimensions (memory read + DiT loss by torch's
  FLOP counter, the VLM by formula: 3 x 2 x parameters x tokens for forward + backward);
  the same window after the default burn-in (memory_length = 16 older frames through the VLM and the
  memory without gradients: a VLM forward, 2 x parameters x tokens, per burn-in frame);
  frames through the VLM per supervised frame, also for windows that start before the episode (padded).
* data loading: a local video LeRobotDataset read with the policy's frames (the default burn-in of 16 and a
  window of 16, at stride 8):
  decoded frames/s per worker, which decoder LeRobot picked, and the workers one GPU needs at the paper's
  32 frames per step and the authors' 4 s per step.
Targets: cost with memory <= 1.15x without, VLM passes per supervised frame 1.0, loading not the bound.

    python -m benchmarks.performance.train_step [--device cuda --dtype bfloat16] [--episodes 4]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.harness import autocast, config, parser, policy, report, seconds
from lerobot_policy_memoryvla.action_expert import ActionExpert
from lerobot_policy_memoryvla.envs import MemorySuiteEnv, record
from lerobot_policy_memoryvla.memory import PerceptualCognitiveMemory
from lerobot_policy_memoryvla.summary import build_meta_model, component_counts

WINDOW, PROMPT_TOKENS = 16, 24
PAPER_FRAMES_PER_STEP, PAPER_SECONDS_PER_STEP = 32, 4.0  # per GPU; the authors' report


def training_batch(pol, windows: int, padded: int = 0) -> dict[str, torch.Tensor]:
    cfg = pol.config
    W = cfg.memory_burn_in + cfg.memory_window  # frames loaded per sample
    device = cfg.device
    pad = torch.zeros(windows, W, dtype=torch.bool, device=device)
    pad[:, :padded] = True
    n_actions = len(cfg.action_delta_indices)
    mask = torch.zeros(windows, cfg.tokenizer_max_length, dtype=torch.long, device=device)
    mask[:, :PROMPT_TOKENS] = 1
    return {
        "observation.image": torch.rand(windows, W, 3, cfg.image_size, cfg.image_size, device=device),
        "observation.image_is_pad": pad,
        "action": torch.rand(windows, n_actions, 7, device=device) * 2 - 1,
        "action_is_pad": torch.zeros(windows, n_actions, dtype=torch.bool, device=device),
        "timestamp": torch.full((windows,), 20.0, device=device),
        "observation.language.tokens": torch.randint(
            0, 256, (windows, cfg.tokenizer_max_length), device=device
        ),
        "observation.language.attention_mask": mask,
    }


def step(pol, batch):
    pol.zero_grad(set_to_none=True)
    loss, info = pol.forward(batch)
    loss.backward()
    return info


def paper_flops_per_supervised_frame() -> tuple[float, float, float]:
    """(with memory, without, the default burn-in's share) FLOPs of one supervised frame's training step,
    forward + backward, at the paper's dimensions: the memory read of a 16-frame window and the DiT loss
    (4 noise draws) counted by torch's FLOP counter, the VLM by formula (3 x 2 x parameters x tokens); the
    burn-in of memory_length frames per window of 16: VLM forwards (2 x parameters x tokens) and a memory
    step each, counted with the bank full."""
    cfg = config("paper")
    torch.manual_seed(0)
    memory = PerceptualCognitiveMemory.from_config(cfg, 256)
    expert = ActionExpert.from_config(cfg).train()
    p = torch.randn(1, WINDOW, 256, cfg.perceptual_dim, requires_grad=True)
    c = torch.randn(1, WINDOW, 1, cfg.cognitive_dim, requires_grad=True)
    t, valid = torch.arange(WINDOW, dtype=torch.float32)[None], torch.ones(1, WINDOW, dtype=torch.bool)
    with FlopCounterMode(display=False) as counter:
        fused_p, fused_c, _ = memory(None, p, c, t, valid)  # the window's frames, read at once
        (fused_p.sum() + fused_c.sum()).backward()
    memory_per_frame = counter.get_total_flops() / WINDOW
    with FlopCounterMode(display=False) as counter:
        expert.loss(p[:, -1], c[:, -1], torch.randn(1, cfg.chunk_size, 7)).sum().backward()
    expert_per_frame = counter.get_total_flops()
    counts = component_counts(build_meta_model(cfg))
    vlm_per_frame = (
        3
        * 2
        * (
            (counts["dino"] + counts["siglip"] + counts["projector"] + counts["se_compression"]) * 256
            + counts["llm"] * (1 + 256 + PROMPT_TOKENS)
        )
    )
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        memory(None, p, c, t, valid)  # a burn-in frame's memory step costs at most a window read
    burn_in_per_frame = cfg.memory_burn_in / WINDOW * (vlm_per_frame / 3 + counter.get_total_flops() / WINDOW)
    with_memory = vlm_per_frame + memory_per_frame + expert_per_frame
    return with_memory, vlm_per_frame + expert_per_frame, burn_in_per_frame


def loading(args, episodes: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.import_utils import get_safe_default_video_backend

    with tempfile.TemporaryDirectory() as tmp:
        # A LIBERO-sized camera (256 px, 10 fps) on PushButtons' episodes (about 110 frames each).
        env = MemorySuiteEnv(task="PushButtons", image_size=256)
        record(env, episodes, Path(tmp) / "data", repo_id="local/pushbuttons", progress=False)
        cfg = config("tiny", memory_window=WINDOW, n_action_steps=8)
        delta = {"observation.image": [i / env.fps for i in cfg.observation_delta_indices]}
        backend = get_safe_default_video_backend()  # what lerobot-train uses by default
        dataset = LeRobotDataset(
            "local/pushbuttons", root=Path(tmp) / "data", delta_timestamps=delta, video_backend=backend
        )
        items = min(40, len(dataset))
        dataset[0]  # open the decoder
        start = time.perf_counter()
        for i in range(items):
            dataset[(i * 37) % len(dataset)]
        elapsed = time.perf_counter() - start
        loaded = len(cfg.observation_delta_indices)  # burn-in + window frames per sample
        frames_per_s = items * loaded / elapsed
        needed = PAPER_FRAMES_PER_STEP * loaded / WINDOW / PAPER_SECONDS_PER_STEP
        return {
            "decoder": backend,
            "decoded frames/s per worker": frames_per_s,
            "frames/s one GPU needs (32 supervised per 4 s step, with the burn-in's)": needed,
            "workers needed per GPU": max(1, int(-(-needed // frames_per_s))),
        }


def main() -> None:
    p = parser(__doc__)
    p.add_argument(
        "--episodes", type=int, default=4, help="episodes of the video dataset for the loading test"
    )
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    rows = []
    common = {"fps": 10.0, "augment_images": False}
    memory = {"memory_window": WINDOW, "n_action_steps": 8, **common}
    with_memory = policy("tiny", args.device, memory_burn_in=0, **memory).train()
    with_burn_in = policy("tiny", args.device, **memory).train()  # the default: memory_length frames
    no_memory = policy("tiny", args.device, memory_type="none", memory_window=1, **common).train()
    for name, pol, windows, padded in (
        ("memory, window 16", with_memory, 1, 0),
        ("no memory, window 1", no_memory, WINDOW, 0),
        ("memory, window 16, first 8 slots padded", with_memory, 2, 8),
        (f"memory, window 16, default burn-in ({with_burn_in.config.memory_burn_in})", with_burn_in, 1, 0),
    ):
        batch = training_batch(pol, windows, padded)
        supervised = int((~batch["observation.image_is_pad"][:, pol.config.memory_burn_in :]).sum())
        with autocast(args):
            info = step(pol, batch)
            t = seconds(lambda pol=pol, batch=batch: step(pol, batch), args.repeats, args.device)
        rows.append({
            "tiny preset": name,
            "supervised frames": supervised,
            "VLM frames per supervised frame": info["vlm_frames"] / supervised,
            "ms per supervised frame": 1e3 * t / supervised,
        })  # fmt: skip
    tiny_ratio = rows[0]["ms per supervised frame"] / rows[1]["ms per supervised frame"]
    burn_in_ratio = rows[3]["ms per supervised frame"] / rows[0]["ms per supervised frame"]
    flops_with, flops_without, flops_burn_in = paper_flops_per_supervised_frame()
    report(
        __file__,
        args,
        rows,
        tiny_cost_ratio_memory_over_none=tiny_ratio,
        paper_gflop_per_supervised_frame_memory=flops_with / 1e9,
        paper_gflop_per_supervised_frame_none=flops_without / 1e9,
        paper_cost_ratio_memory_over_none=flops_with / flops_without,
        tiny_cost_ratio_default_burn_in_over_window_alone=burn_in_ratio,
        paper_cost_ratio_default_burn_in_over_window_alone=(flops_with + flops_burn_in) / flops_with,
        vlm_frames_per_supervised_frame_padded=rows[2]["VLM frames per supervised frame"],
        **loading(args, args.episodes),
    )


if __name__ == "__main__":
    main()
