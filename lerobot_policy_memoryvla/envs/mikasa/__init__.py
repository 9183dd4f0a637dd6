"""Mikasa-Robo 1.0.0 on ManiSkill3 for LeRobot: the env config ``--env.type=mikasa`` over the official VLA
protocol (``suite.py``), privileged scripted experts and their recorder (``python -m
lerobot_policy_memoryvla.envs.mikasa record ...``), and a check of every task on this machine (``python -m
lerobot_policy_memoryvla.envs.mikasa check``). Importing this package does not import ManiSkill: the
simulator loads when an env is made (``make mikasa`` installs it). Importing it does point ManiSkill at the
venv's assets and Vulkan driver (unless you set ``MS_ASSET_DIR`` / ``VK_ICD_FILENAMES``): ManiSkill reads
them once, when it is first imported, which may be before an env is made."""

from .env_config import MikasaEnv, check_tasks, make_mikasa_env
from .suite import use_assets_of_venv, use_vulkan_driver_of_venv

use_assets_of_venv()
use_vulkan_driver_of_venv()

__all__ = ["MikasaEnv", "check_tasks", "make_mikasa_env"]
