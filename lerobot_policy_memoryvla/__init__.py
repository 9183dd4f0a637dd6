"""MemoryVLA (Shi et al., ICLR 2026) as a LeRobot policy plugin.

Importing the package registers the policy type ``memoryvla`` (config, policy, processor steps), the
environment type ``memory_suite`` and its Gymnasium tasks.
"""

from . import memory_suite
from .configuration_memoryvla import MemoryVLAConfig
from .memory_suite import make_memory_env
from .modeling_memoryvla import MemoryVLAPolicy
from .processor_memoryvla import make_memoryvla_pre_post_processors

__all__ = [
    "MemoryVLAConfig",
    "MemoryVLAPolicy",
    "make_memory_env",
    "make_memoryvla_pre_post_processors",
    "memory_suite",
]
