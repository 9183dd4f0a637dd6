"""A simulated arm over a memory-suite task as a LeRobot ``Robot`` (``--robot.type=memory_suite_arm``): a
deployment dry run with ``lerobot-rollout`` on the CPU before a real arm.

It exposes what a real arm does: a camera (``front``, HWC uint8) and joint-like state (``x.pos``, ...,
``gripper_right.pos``, floats) as its observation, and its commands as floats named as lerobot-rollout
expects them (``.vel`` for the end-effector's velocities ``x.vel`` ... ``yaw.vel``, the suite's deltas;
``gripper.pos``). Time passes only when an action is sent: each ``send_action`` steps the suite's env once.

Episodes, as lerobot-rollout's episodic strategy runs them: the scene is one episode of the task. When it
ends (success, a wrong cup, the time limit) the arm holds still and ignores actions, and the scene's
outcome is appended to ``outcome_log`` (one JSON line: seed, success, steps). Between episodes the strategy
drives the arm home (``--strategy.reset_to_initial_position=true``, its default without a teleoperator):
a pose command over the ``.pos`` keys, which is where this simulated operator resets the scene, with the
next seed (``seed``, ``seed + 1``, ...: the seeds of ``lerobot-eval --seed=<seed>`` at batch size 1).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from lerobot.robots import Robot, RobotConfig

from .env_config import STATE_NAMES, MemorySuiteEnv
from .tasks import DEFAULTS

CAMERA = "front"
# The arm's commands, in the order of the suite's action vector (env_config.ACTION_NAMES: dx ... gripper).
COMMANDS = ("x.vel", "y.vel", "z.vel", "roll.vel", "pitch.vel", "yaw.vel", "gripper.pos")


@RobotConfig.register_subclass("memory_suite_arm")
@dataclass(kw_only=True)
class MemorySuiteArmConfig(RobotConfig):
    """``--robot.type=memory_suite_arm``.

    task: the memory-suite task its scenes are episodes of (ShellGame, PushButtons, RememberColor-3/5/9).
    seed: the first scene's seed; each later scene takes the next.
    image_size: the camera's side in pixels (the suite's; a policy's preprocessor resizes what it gets).
    outcome_log: a file to which every finished scene appends one JSON line (seed, success, steps).
    """

    task: str = "ShellGame"
    seed: int = 100_000
    image_size: int = DEFAULTS.image_size
    outcome_log: str | None = None


class MemorySuiteArm(Robot):
    """See the module docstring."""

    config_class = MemorySuiteArmConfig
    name = "memory_suite_arm"

    def __init__(self, config: MemorySuiteArmConfig):
        super().__init__(config)
        self.config = config
        self._env = None
        self._observation: dict | None = None
        self._scene = -1  # scenes started since connect()
        self._steps = 0  # actions taken in the current scene
        self._done = self._success = self._logged = False

    @cached_property
    def observation_features(self) -> dict:
        size = self.config.image_size
        return {f"{name}.pos": float for name in STATE_NAMES} | {CAMERA: (size, size, 3)}

    @cached_property
    def action_features(self) -> dict:
        return dict.fromkeys(COMMANDS, float)

    @property
    def is_connected(self) -> bool:
        return self._env is not None

    @property
    def scene_done(self) -> bool:
        """Whether the current scene has ended (success, a wrong cup, the time limit): the arm holds still."""
        return self._done

    @property
    def is_calibrated(self) -> bool:
        return True  # a simulation needs no calibration

    def calibrate(self) -> None:
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        env = MemorySuiteEnv(task=self.config.task, image_size=self.config.image_size)
        self._env = env.make_env(self.config.task)
        self._new_scene()

    def _new_scene(self) -> None:
        self._scene += 1
        self._observation, _ = self._env.reset(seed=self.config.seed + self._scene)
        self._steps, self._done, self._success, self._logged = 0, False, False, False

    def _require_connection(self) -> None:
        if not self.is_connected:
            raise ConnectionError(f"{self} is not connected: call connect() first.")

    def get_observation(self) -> dict:
        self._require_connection()
        state = self._observation["agent_pos"]
        return {f"{name}.pos": float(state[i]) for i, name in enumerate(STATE_NAMES)} | {
            CAMERA: self._observation["pixels"].copy()
        }

    def send_action(self, action: dict) -> dict:
        """Steps the scene with ``action`` (the COMMANDS keys), or, for a pose command over the state's ``.pos``
        keys (lerobot-rollout driving the arm home between episodes), resets an acted-on scene."""
        self._require_connection()
        if set(action) <= set(self.observation_features) - {CAMERA}:
            if self._steps:
                self._log()
                self._new_scene()
            return action
        missing = [name for name in COMMANDS if name not in action]
        if missing:
            raise KeyError(f"The action lacks {missing}; {self.name} takes {list(COMMANDS)}.")
        values = np.array([float(action[name]) for name in COMMANDS], dtype=np.float32)
        if not np.isfinite(values).all():
            named = dict(zip(COMMANDS, values.tolist(), strict=True))
            raise ValueError(f"The action has non-finite values: {named}.")
        if self._done:  # the scene is over: hold still until it is reset
            return action
        self._observation, _, terminated, truncated, info = self._env.step(values)
        self._steps += 1
        self._success = bool(info.get("is_success", False))
        if terminated or truncated:
            self._done = True
            self._log()
        return action

    def _log(self) -> None:
        """The current scene's JSON line, once: when it ends, or when it is cut short (reset or
        disconnected before its end: ``finished`` false)."""
        if self._logged or self.config.outcome_log is None:
            return
        self._logged = True
        line = {
            "seed": self.config.seed + self._scene,
            "success": self._success,
            "finished": self._done,
            "steps": self._steps,
        }
        with open(self.config.outcome_log, "a") as file:
            file.write(json.dumps(line) + "\n")

    def disconnect(self) -> None:
        if self._env is not None:
            if self._steps:
                self._log()
            self._env.close()
            self._env = None
