"""The cue-target diagnostic policy: MemoryVLA whose training loss adds cross-entropies that teach the
working-memory tokens of each cue frame (perceptual and cognitive: what the bank stores) the right candidate
(ShellGameTouch: the mug that hides the ball).

A privileged diagnostic, not the paper's training: the label comes from the simulator. It asks whether an
entry that is made to hold the answer is retrieved at the choice and used by the action expert. The heads
only train; a checkpoint without them (``plain_checkpoint``) is an ordinary memoryvla policy."""

from __future__ import annotations

import json
import shutil
from dataclasses import fields
from pathlib import Path

import torch
import torch.nn.functional as F
from huggingface_hub.constants import CONFIG_NAME, SAFETENSORS_SINGLE_FILE
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from lerobot_policy_memoryvla.configuration_memoryvla import MemoryVLAConfig
from lerobot_policy_memoryvla.modeling_memoryvla import MemoryVLAPolicy

from .configuration_cue_target import CUE_TARGET_TYPE, MemoryVLACueTargetConfig

HEADS = "cue_heads"  # the heads' state-dict prefix: what plain_checkpoint leaves out
N_CANDIDATES = 3  # ShellGameTouch's mugs
CUE_STREAMS = ("perceptual", "cognitive")  # the working-memory tokens a head reads, one head each
# the config's fields beyond MemoryVLA's: what plain_checkpoint drops from config.json
CUE_FIELDS = {f.name for f in fields(MemoryVLACueTargetConfig)} - {f.name for f in fields(MemoryVLAConfig)}


class MemoryVLACueTargetPolicy(MemoryVLAPolicy):
    config_class = MemoryVLACueTargetConfig
    name = CUE_TARGET_TYPE

    def __init__(self, config: MemoryVLACueTargetConfig, **kwargs):
        super().__init__(config, **kwargs)
        labels = config.read_labels()
        # [E, 2] (right candidate, cue frames) by episode index
        self.register_buffer(
            "_cue_labels",
            torch.tensor([labels["slots"], labels["cue_steps"]]).T.contiguous(),
            persistent=False,
        )
        # one linear head per stream of working memory, as cue_learnability trains them
        cognition = self.model.cognition
        widths = (cognition.num_perceptual_tokens * cognition.perceptual_dim, cognition.cognitive_dim)
        self.cue_heads = nn.ModuleDict(
            {
                stream: nn.Linear(width, N_CANDIDATES)
                for stream, width in zip(CUE_STREAMS, widths, strict=True)
            }
        )
        # training forward calls so far: lerobot-train makes one per step (not saved, so a resumed run
        # would warm up again)
        self.training_calls = 0

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean", **noise) -> tuple[Tensor, dict]:
        """MemoryVLA's loss plus ``cue_weight`` x the heads' cross-entropies (summed) over the batch's cue
        frames (burn-in frames included: they are encoded again here, with gradients), added to every
        sample's loss. For the first ``cue_warmup_steps`` training calls the loss is the heads' term alone
        (per sample: the same term for each), and the action loss is not computed."""
        episode = batch["episode_index"].reshape(-1).long()  # [B]
        if int(episode.max()) >= len(self._cue_labels):
            raise IndexError(
                f"episode_index {int(episode.max())} is past the {len(self._cue_labels)} episodes of "
                f"{self.config.cue_labels}"
            )
        heads_alone = self.training and self.training_calls < self.config.cue_warmup_steps
        self.training_calls += self.training
        if heads_alone:
            loss = torch.zeros(
                len(episode) if reduction == "none" else (), device=episode.device
            )  # [B] or []
            info = {}
        else:
            loss, info = super().forward(batch, reduction, **noise)
        info["heads_alone"] = float(heads_alone)
        windows = self.training_windows(batch)  # the same windows: no augmentation (the config checks it)
        frame = (windows.timesteps * self.config.memory_stride).round().long()  # [B, F] index in the episode
        slot, cue_steps = self._cue_labels[episode].unbind(1)  # [B], [B]
        rows, cols = (windows.valid & (frame < cue_steps[:, None])).nonzero(as_tuple=True)  # [K], [K]
        info["cue_frames"] = rows.numel()
        if not rows.numel():
            if heads_alone:  # no cue frame to learn from, but lerobot-train backpropagates the loss
                loss = loss + 0 * sum(w.sum() for w in self.cue_heads.parameters())
            return loss, info
        tokens, mask = self._prompt(batch)  # [B, S] each
        p, c = self.model.cognition(
            windows.images[rows, cols], tokens[rows], mask[rows]
        )  # [K, N_p, d_p], [K, 1, d_c]
        logits = self.cue_logits(p, c)
        cue_loss = sum(F.cross_entropy(x.float(), slot[rows]) for x in logits.values())
        info["cue_loss"] = cue_loss.item()
        for stream, x in logits.items():
            info[f"cue_accuracy_{stream}"] = (x.argmax(1) == slot[rows]).float().mean().item()
        return loss + self.config.cue_weight * cue_loss, info

    def cue_logits(self, p: Tensor, c: Tensor) -> dict[str, Tensor]:
        """Each head's logits [K, N_CANDIDATES] (by stream) from K frames' working-memory tokens
        p [K, N_p, d_p] and c [K, 1, d_c]."""
        tokens_of = dict(zip(CUE_STREAMS, (p.flatten(1), c[:, 0]), strict=True))  # [K, N_p * d_p], [K, d_c]
        return {stream: head(tokens_of[stream]) for stream, head in self.cue_heads.items()}


def plain_checkpoint(source: Path, target: Path) -> Path:
    """``source``, a cue-target checkpoint folder, as a plain memoryvla one in ``target`` (written once):
    the config's type and fields MemoryVLA's, the weights without the heads. Returns ``target``."""
    if (target / SAFETENSORS_SINGLE_FILE).exists():
        return target
    config = json.loads((source / CONFIG_NAME).read_text())
    if config["type"] != CUE_TARGET_TYPE:
        raise ValueError(f"{source} holds a {config['type']!r} policy, not a {CUE_TARGET_TYPE} one")
    for field in CUE_FIELDS:
        config.pop(field)
    config["type"] = "memoryvla"
    weights = load_file(source / SAFETENSORS_SINGLE_FILE)
    kept = {name: w for name, w in weights.items() if not name.startswith(f"{HEADS}.")}
    partial = target.with_name(target.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    shutil.copytree(source, partial, ignore=shutil.ignore_patterns("train_config.json"))
    (partial / CONFIG_NAME).write_text(json.dumps(config, indent=4) + "\n")
    save_file(kept, partial / SAFETENSORS_SINGLE_FILE, metadata={"format": "pt"})
    shutil.rmtree(target, ignore_errors=True)
    partial.rename(target)
    return target
