"""Mikasa-Robo on ManiSkill3 for LeRobot: the env config ``--env.type=mikasa``, the VLA protocol of
RememberColor on the PyPI release's scenes, a privileged scripted expert and its recorder
(``python -m lerobot_policy_memoryvla.envs.mikasa record ...``), and an offline check of every task
(``python -m lerobot_policy_memoryvla.envs.mikasa check``). Importing this package does not import ManiSkill:
the simulator loads when an env is made (``make mikasa`` installs it)."""

from .env_config import MikasaEnv, check_tasks, make_mikasa_env

__all__ = ["MikasaEnv", "check_tasks", "make_mikasa_env"]
