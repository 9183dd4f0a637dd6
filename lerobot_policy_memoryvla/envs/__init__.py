"""The simulators the plugin brings to LeRobot, apart from the policy (neither imports the other).

- ``memory_suite``: CPU memory tasks (ShellGame, PushButtons, RememberColor), ``--env.type=memory_suite``.
- ``mikasa``: Mikasa-Robo on ManiSkill3, ``--env.type=mikasa`` (``make mikasa`` installs the simulator).
- ``libero_setup``: makes LeRobot's own ``--env.type=libero`` run offline (``make libero``).
- ``record``: a scripted expert's episodes of either env type as a LeRobotDataset.

Importing this package registers both env types with LeRobot; ManiSkill loads only when a Mikasa env is made.
"""

from . import memory_suite, mikasa
from .common import TaskEnvConfig
from .memory_suite import MemorySuiteEnv, make_memory_env
from .mikasa import MikasaEnv, make_mikasa_env
from .recording import record

__all__ = [
    "MemorySuiteEnv",
    "MikasaEnv",
    "TaskEnvConfig",
    "make_memory_env",
    "make_mikasa_env",
    "memory_suite",
    "mikasa",
    "record",
]
