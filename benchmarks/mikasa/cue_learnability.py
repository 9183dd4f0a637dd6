"""Can the ``cpu`` preset's VLM learn to see ShellGameTouch's cue at all? Supervised, from the cue frame.

The policies of ``memory_vs_none`` choose a mug no better than a random pick, and ``cue_probe`` finds the
ball's slot only weakly in their tokens on the cue frame. This asks the question without the action loss,
the memory or the DiT in the way: the policy's own ``VisionLanguageCognition`` (built by the config, random
init, the processor's instruction prompt) is trained end to end, with a linear head on its perceptual
tokens and another on its cognitive token, to name the slot (left / middle / right) of the ball on the
episode's first frame (step 0: the ball alone, no mugs). The slot is a coarse target: the three slots are
0.2 m apart, the mugs' row is placed within +-0.1 m, so the ball's y alone decides it.

Frames: ``--episodes`` resets from seed 10000 (neither the demonstrations' seeds, nor the evaluation's, nor
``cue_probe``'s), both cameras; the first 2/3 train, the rest are held out. Each probe trains with the
optimizer lerobot-train builds for the policy (AdamW, the policy's parameter groups: ``vision_lr`` for the
vision backbones, the lr for the rest and the heads, gradient clip 1.0), ``--batch`` frames a step (16),
and prints every ``--every`` steps the held-out accuracy (chance 33%) and the cognitive token's spread over
the held-out frames (the norm of its std across them over the norm of their mean, in %: how much it
depends on the image at all). ``--seeds`` trains each probe once per seed (the initialisation and the
batches' draw): how reliably, not only whether, the token learns the slot.
``--train-on`` trains on a recording's first frames instead (as the policy sees them: decoded from its
videos; with ``--live`` the same scenes rendered again at their seeds; with ``--every-cue-frame`` every
frame that shows the cue, as the policy's cue target trains on them), labelled by ``cue_target``'s label
file, and holds out the last third of the resets as before.

    python -m benchmarks.mikasa.cue_learnability [--probes "top p16 lr 0.001,..."] [--steps 800] [--seeds 0] [--batch 16]
        [--train-on outputs/mikasa_dart/data_... --labels outputs/mikasa_cue_target/cue_labels_....json [--every-cue-frame]]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import OBS_IMAGES, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor, nn

from benchmarks.harness import results_path, write_results
from lerobot_policy_memoryvla.configuration_memoryvla import MemoryVLAConfig
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.envs.mikasa.experts import touch_scene
from lerobot_policy_memoryvla.modeling_memoryvla import MemoryVLAPolicy
from lerobot_policy_memoryvla.presets import PRESETS, resized_llama
from lerobot_policy_memoryvla.processor_memoryvla import make_memoryvla_pre_post_processors

TASK = "ShellGameTouch-VLA-v0"
FIRST_SEED = 10_000
CAMERAS = ("top", "wrist")


@dataclass(frozen=True)
class Probe:
    """One training of the VLM on the cue frames: the camera, the ViTs' patch size, the lr of everything
    but the vision backbones, theirs (None: the lr), the LLM's layers and width (None: the preset's
    2 x 64; ``resized_llama``), and the LLM's own lr (None: the lr)."""

    camera: str
    patch: int
    lr: float
    vision_lr: float | None = None
    llm: tuple[int, int] | None = None
    llm_lr: float | None = None

    @property
    def name(self) -> str:
        vision = "" if self.vision_lr is None else f" vision {self.vision_lr:g}"
        llm = "" if self.llm is None else f" llm {self.llm[0]}x{self.llm[1]}"
        llm += "" if self.llm_lr is None else f" llm lr {self.llm_lr:g}"
        return f"{self.camera} p{self.patch} lr {self.lr:g}{vision}{llm}"

    def llm_config(self) -> dict:
        preset = PRESETS["cpu"]["llm_config"]
        return preset if self.llm is None else resized_llama(preset, *self.llm)

    def config(self) -> MemoryVLAConfig:
        vit = {**PRESETS["cpu"]["dino_kwargs"], "patch_size": self.patch}
        return MemoryVLAConfig.for_camera(
            f"{OBS_IMAGES}.{self.camera}",
            preset="cpu",
            device="cpu",
            dino_kwargs=vit,
            siglip_kwargs={**PRESETS["cpu"]["siglip_kwargs"], **vit},
            optimizer_lr=self.lr,
            vision_lr=self.vision_lr,
            llm_lr=self.llm_lr,
            llm_config=self.llm_config(),
        )


# The memory_vs_none rows' setting (lr 1e-3 everywhere), the same with the vision backbones at 1e-4, that
# at the paper's token count (8 px patches: a 16 x 16 grid), the hand camera's two settings, and the
# second of them with a deeper, a wider and a deeper and wider LLM (does its EOS state then hold the cue?),
# and the wider one with the LLM at the backbones' lr (does its EOS state still collapse to a constant?).
PROBES = [
    Probe("top", 16, 1e-3),
    Probe("top", 16, 1e-3, 1e-4),
    Probe("top", 8, 1e-3, 1e-4),
    Probe("wrist", 16, 1e-3),
    Probe("wrist", 16, 1e-3, 1e-4),
    Probe("wrist", 16, 1e-3, 1e-4, llm=(4, 64)),
    Probe("wrist", 16, 1e-3, 1e-4, llm=(2, 128)),
    Probe("wrist", 16, 1e-3, 1e-4, llm=(4, 128)),
    Probe("wrist", 16, 1e-3, 1e-4, llm=(2, 128), llm_lr=1e-4),
]


def cue_frames(seeds) -> tuple[dict[str, torch.Tensor], torch.Tensor, str]:
    """The first frame of the episode of each of ``seeds``: camera -> [N, 3, 128, 128] in [0, 1], the
    ball's slot [N], and the task's instruction."""
    env = make_mikasa_env(TASK, wrist_camera=True)
    frames: dict[str, list] = {camera: [] for camera in CAMERAS}
    slots = []
    for seed in seeds:
        observation, _ = env.reset(seed=seed)
        for camera, images in frames.items():
            images.append(torch.from_numpy(observation["pixels"][camera]).permute(2, 0, 1))
        slots.append(touch_scene(env.env).right)
    instruction = env.task_description()
    env.close()
    images = {camera: torch.stack(x).float() / 255 for camera, x in frames.items()}
    return images, torch.tensor(slots), instruction


def recorded_cue_frames(
    recording: Path, labels: Path, live: bool, every_cue_frame: bool = False
) -> tuple[dict[str, Tensor], Tensor]:
    """Each recorded episode's first frame (camera -> [E, 3, H, W] in [0, 1]) and its slot [E], from
    ``labels`` (``cue_target``'s file, by episode index): decoded from the dataset's videos, or with
    ``live`` rendered again by a reset at the episode's seed (the same scene, not through the video).
    ``every_cue_frame``: every frame that shows the cue instead (the first ``cue_steps`` of each episode,
    as the policy's cue target trains on them; [N, 3, H, W] and [N]), decoded."""
    dataset = LeRobotDataset(f"local/{recording.name}", root=recording)
    starts = [int(i) for i in dataset.meta.episodes["dataset_from_index"]]
    labelled = json.loads(labels.read_text())
    if len(labelled["slots"]) != len(starts):
        raise ValueError(f"{labels} labels {len(labelled['slots'])} episodes; {recording} has {len(starts)}")
    if live and every_cue_frame:
        raise ValueError("every_cue_frame decodes the recording: it does not go with live")
    if live:
        images, _, _ = cue_frames(labelled["seeds"])
        return images, torch.tensor(labelled["slots"])
    shown = labelled["cue_steps"] if every_cue_frame else [1] * len(starts)
    rows = [
        (start + k, slot)
        for start, n, slot in zip(starts, shown, labelled["slots"], strict=True)
        for k in range(n)
    ]
    frames = [dataset[i] for i, _ in rows]
    images = {c: torch.stack([f[f"{OBS_IMAGES}.{c}"] for f in frames]) for c in CAMERAS}
    return images, torch.tensor([slot for _, slot in rows])


def train_probe(
    probe: Probe,
    images: Tensor,
    slots: Tensor,
    instruction: str,
    steps: int,
    every: int,
    seed: int,
    n_train: int,
    batch: int,
):
    """Held-out accuracy of the perceptual-token and cognitive-token heads every ``every`` steps, from
    ``seed``'s initialisation and batches of ``batch`` frames: trained on the first ``n_train`` frames,
    held out on the rest."""
    config = probe.config()
    torch.manual_seed(seed)
    policy = MemoryVLAPolicy(config, load_pretrained_weights=False)
    cognition = policy.model.cognition
    pre, _ = make_memoryvla_pre_post_processors(config)
    prompt = pre({config.camera_key: images[:1], "task": [instruction]})
    tokens, mask = prompt[OBS_LANGUAGE_TOKENS], prompt[OBS_LANGUAGE_ATTENTION_MASK]  # [1, S] each
    heads = nn.ModuleDict(
        {
            "perceptual tokens": nn.Linear(cognition.num_perceptual_tokens * cognition.perceptual_dim, 3),
            "cognitive token": nn.Linear(cognition.cognitive_dim, 3),
        }
    )
    groups = policy.get_optim_params() + [{"params": list(heads.parameters())}]
    optimizer = torch.optim.AdamW(groups, lr=config.optimizer_lr, weight_decay=config.optimizer_weight_decay)

    def encode(x: Tensor) -> tuple[dict[str, Tensor], Tensor]:
        """Each head's logits [B, 3] and the cognitive token [B, d_c] of the frames x."""
        p, c = cognition(x, tokens.expand(len(x), -1), mask.expand(len(x), -1))  # [B, N_p, d_p], [B, 1, d_c]
        logits = {
            "perceptual tokens": heads["perceptual tokens"](p.flatten(1)),
            "cognitive token": heads["cognitive token"](c[:, 0]),
        }
        return logits, c[:, 0]

    def held_out() -> dict[str, float]:
        """Each head's accuracy on the held-out frames, and how much the cognitive token varies across
        them: the norm of its per-dimension std over the norm of its mean, in %."""
        policy.eval()
        with torch.no_grad():
            out = [encode(images[i : i + 50]) for i in range(n_train, len(slots), 50)]
        policy.train()
        c = torch.cat([token for _, token in out])  # [N_held_out, d_c]
        accuracy = {
            name: 100
            * float((torch.cat([o[name] for o, _ in out]).argmax(1) == slots[n_train:]).float().mean())
            for name in heads
        }
        return {**accuracy, "cognitive spread": 100 * float(c.std(0).norm() / c.mean(0).norm())}

    at_init = held_out()["cognitive spread"]
    generator = torch.Generator().manual_seed(seed)
    curve, start = [], time.perf_counter()
    for step in range(1, steps + 1):
        rows = torch.randint(0, n_train, (batch,), generator=generator)
        loss = sum(F.cross_entropy(out, slots[rows]) for out in encode(images[rows])[0].values())
        optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_([p for g in groups for p in g["params"]], config.optimizer_grad_clip_norm)
        optimizer.step()
        if step % every == 0:
            curve.append({"step": step, **held_out()})
            print(f"  {probe.name}, seed {seed}, step {step}: {curve[-1]}", flush=True)
    return {
        "probe": probe.name,
        "seed": seed,
        "batch": batch,
        "cognitive spread at init": at_init,
        "s_per_step": (time.perf_counter() - start) / steps,
        "curve": curve,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--steps", type=int, default=800)
    parser.add_argument("--every", type=int, default=200)
    parser.add_argument("--batch", type=int, default=16, help="frames per training step")
    parser.add_argument("--seeds", default="0", help="comma-separated seeds; each probe trains once per seed")
    parser.add_argument(
        "--probes", default=None, help=f"comma-separated names, of {[p.name for p in PROBES]}; default: all"
    )
    parser.add_argument("--train-on", type=Path, default=None, help="a recording whose first frames train")
    parser.add_argument("--labels", type=Path, default=None, help="--train-on's label file (cue_target's)")
    parser.add_argument(
        "--live", action="store_true", help="--train-on's scenes rendered again at their seeds, not decoded"
    )
    parser.add_argument(
        "--every-cue-frame",
        action="store_true",
        help="--train-on's every frame that shows the cue (1-5 an episode), not only the first",
    )
    parser.add_argument("--json", type=Path, default=results_path(__file__), help="where the curves go")
    args = parser.parse_args()
    chosen = PROBES if args.probes is None else [p for p in PROBES if p.name in args.probes.split(",")]
    if args.probes is not None and len(chosen) != len(args.probes.split(",")):
        raise ValueError(f"--probes {args.probes!r}: each must be one of {[p.name for p in PROBES]}")
    if args.train_on is not None and args.labels is None:
        raise ValueError("--train-on needs --labels (cue_target's label file of that recording)")
    n_train = 2 * args.episodes // 3
    first = FIRST_SEED + (n_train if args.train_on is not None else 0)  # --train-on: only the held-out resets
    images, slots, instruction = cue_frames(range(first, FIRST_SEED + args.episodes))
    print(f"{TASK}: {len(slots)} cue frames from seed {first}, slots {slots.bincount().tolist()}")
    if args.train_on is not None:
        recorded, recorded_slots = recorded_cue_frames(
            args.train_on, args.labels, args.live, args.every_cue_frame
        )
        images = {c: torch.cat([recorded[c], x]) for c, x in images.items()}
        slots, n_train = torch.cat([recorded_slots, slots]), len(recorded_slots)
        print(
            f"training on {n_train} {'cue' if args.every_cue_frame else 'first'} frames of {args.train_on}"
            f"{', rendered again' if args.live else ''}"
        )
    seeds = [int(seed) for seed in args.seeds.split(",")]
    rows = [
        train_probe(
            p, images[p.camera], slots, instruction, args.steps, args.every, seed, n_train, args.batch
        )
        for p in chosen
        for seed in seeds
    ]
    print("held-out accuracy, perceptual / cognitive (the cognitive token's spread):")
    print("| probe | seed | s per step | " + " | ".join(f"step {c['step']}" for c in rows[0]["curve"]) + " |")
    print("|---|---|---|" + "---|" * len(rows[0]["curve"]))
    for row in rows:
        cells = " | ".join(
            f"{c['perceptual tokens']:.0f}% / {c['cognitive token']:.0f}% ({c['cognitive spread']:.1f}%)"
            for c in row["curve"]
        )
        print(f"| {row['probe']} | {row['seed']} | {row['s_per_step']:.2f} | {cells} |")
    write_results(
        args.json,
        {
            "task": TASK,
            "episodes": args.episodes,
            "first_seed": FIRST_SEED,
            "held_out": len(slots) - n_train,
            "trained_on": None if args.train_on is None else str(args.train_on),
            "rendered_again": args.live,
            "every_cue_frame": args.every_cue_frame,
            "rows": rows,
        },
    )


if __name__ == "__main__":
    main()
