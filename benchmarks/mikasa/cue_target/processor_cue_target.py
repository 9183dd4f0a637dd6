"""The cue-target policy's processors are MemoryVLA's: LeRobot finds them here by the policy type's name."""

from lerobot_policy_memoryvla.processor_memoryvla import (
    make_memoryvla_pre_post_processors as make_memoryvla_cue_target_pre_post_processors,
)

__all__ = ["make_memoryvla_cue_target_pre_post_processors"]
