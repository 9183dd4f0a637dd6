"""MemoryVLA (Shi et al., ICLR 2026) as a LeRobot policy plugin.

Importing the package registers the policy type ``memoryvla`` (config, policy, processor steps).
"""

from .configuration_memoryvla import MemoryVLAConfig
from .modeling_memoryvla import MemoryVLAPolicy
from .processor_memoryvla import make_memoryvla_pre_post_processors

__all__ = ["MemoryVLAConfig", "MemoryVLAPolicy", "make_memoryvla_pre_post_processors"]
