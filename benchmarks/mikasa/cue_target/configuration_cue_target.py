"""The config of the cue-target diagnostic policy (``--policy.type=memoryvla_cue_target``): MemoryVLA with a
privileged auxiliary loss. Not the paper's training and not part of the package: a benchmark-side policy
type, registered only by importing this module (``benchmarks.mikasa.cue_target.lerobot_train`` does)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from lerobot.configs.policies import PreTrainedConfig

from lerobot_policy_memoryvla.configuration_memoryvla import MemoryVLAConfig

CUE_TARGET_TYPE = "memoryvla_cue_target"
LABEL_KEYS = ("slots", "cue_steps")  # the label file's lists, one entry per episode index


@PreTrainedConfig.register_subclass(CUE_TARGET_TYPE)
@dataclass
class MemoryVLACueTargetConfig(MemoryVLAConfig):
    """``MemoryVLAConfig`` plus the privileged target: on every frame that shows the cue, a linear head on
    the perceptual tokens and another on the cognitive token are trained, with the action loss, to name the
    right candidate.

    Args:
        cue_labels: a JSON file of the training dataset's episodes, by episode index: "slots" (the right
            candidate's index) and "cue_steps" (how many first frames show the cue).
        cue_weight: the weight of the heads' cross-entropies (summed) against the action loss.
        cue_warmup_steps: training steps at the start on which the heads' cross-entropies are the whole
            loss; the action loss joins after them (0: from the first step). Counted from the policy's
            construction, so a resumed run warms up again.
    """

    cue_labels: str | None = None
    cue_weight: float = 1.0
    cue_warmup_steps: int = 0

    def __post_init__(self):
        super().__post_init__()
        if self.cue_labels is None:
            raise ValueError(f"--policy.type={CUE_TARGET_TYPE} needs --policy.cue_labels (a JSON file)")
        if self.cue_weight <= 0:
            raise ValueError(f"cue_weight must be > 0; got {self.cue_weight}")
        if self.cue_warmup_steps < 0:
            raise ValueError(f"cue_warmup_steps must be >= 0; got {self.cue_warmup_steps}")
        if self.memory_type == "none":
            raise ValueError("memory_type='none' has no bank whose entries the cue target could teach")
        # the loss re-encodes the cue frames from the batch: an augmented window would differ from them
        if self.augment_images:
            raise ValueError(
                "augment_images must be false with the cue target: set --policy.augment_images=false"
            )

    def read_labels(self) -> dict[str, list[int]]:
        """The label file's lists, checked: LABEL_KEYS -> one int per episode index."""
        labels = json.loads(Path(self.cue_labels).read_text())
        missing = [key for key in LABEL_KEYS if key not in labels]
        if missing:
            raise ValueError(f"{self.cue_labels} lacks {missing}; it needs {list(LABEL_KEYS)}")
        if len(labels["slots"]) != len(labels["cue_steps"]):
            raise ValueError(
                f"{self.cue_labels}: {len(labels['slots'])} slots but {len(labels['cue_steps'])} cue_steps"
            )
        return {key: labels[key] for key in LABEL_KEYS}
