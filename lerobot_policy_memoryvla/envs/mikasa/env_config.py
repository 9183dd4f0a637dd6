"""LeRobot environment config for Mikasa-Robo (``--env.type=mikasa``) and the Gymnasium wrapper it builds.

ManiSkill returns batched torch tensors for ``num_envs`` rows; lerobot-eval vectorises single envs itself.
``MikasaEnv`` creates one ManiSkill env per row (CPU physics, CPU renderer) and ``LeRobotMikasa`` turns
it into the env lerobot-eval expects: numpy observations ``{"pixels": {"top": ..., "wrist": ...},
"agent_pos": ...}`` named as in the Mikasa-Robo project's LeRobot conversion (``observation.images.top``,
``observation.images.wrist``, ``observation.state`` = end-effector xyz, roll-pitch-yaw, gripper width),
``info["is_success"]``, the episode ending at the first success (the benchmark scores success at any step),
the VLA protocol's no-op phases (actions are ignored until the cubes appear) and the task instruction.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import ClassVar

import gymnasium as gym
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from ..common import TaskEnvConfig

IMAGE_SIZE = 128  # both Mikasa-Robo cameras render 128 x 128
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
OUTCOMES = ("success", "right cube", "wrong cube", "no cube")


class LeRobotMikasa(gym.Wrapper):
    """One ManiSkill env (``num_envs=1``) as a LeRobot env; see the module docstring."""

    def __init__(self, env: gym.Env, wrist_camera: bool = False, outcome_log: str | None = None):
        super().__init__(env)
        self.wrist_camera = wrist_camera
        self.outcome_log = outcome_log
        # the recorder's dataset fps and lerobot-eval's video fps: the controller's 20 Hz
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": int(env.unwrapped.control_freq)}
        cameras = ["top", "wrist"] if wrist_camera else ["top"]
        image = gym.spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict({name: image for name in cameras}),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (len(STATE_NAMES),), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (len(ACTION_NAMES),), np.float32)
        self._vla = hasattr(env.unwrapped, "expert_state")  # RememberColor*-VLA-v0 (mikasa/tasks.py)
        self._seed: int | None = None
        self._frame = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
        self._reached: list[int] = []

    def task_description(self) -> str:
        from .tasks import LANGUAGE_INSTRUCTION

        return LANGUAGE_INSTRUCTION if self._vla else self.unwrapped.spec.id

    @property
    def task(self) -> str:
        return self.task_description()

    def _observation(self, raw: dict) -> dict:
        from transforms3d.euler import quat2euler

        sensors = raw["sensor_data"]
        pixels = {"top": sensors["base_camera"]["rgb"][0].numpy()}
        if self.wrist_camera:
            pixels["wrist"] = sensors["hand_camera"]["rgb"][0].numpy()
        tcp = raw["extra"]["tcp_pose"][0].double().numpy()  # xyz + quaternion wxyz
        gripper = raw["agent"]["qpos"][0, -2:].sum().item()  # finger gap in metres
        state = np.array([*tcp[:3], *quat2euler(tcp[3:]), gripper], dtype=np.float32)
        self._frame = pixels["top"]
        return {"pixels": pixels, "agent_pos": state}

    def render(self) -> np.ndarray:
        """The last top-camera frame, HWC uint8 (lerobot-eval's videos; ManiSkill's own render is batched)."""
        return self._frame

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        raw, info = self.env.reset(seed=seed, options=options)
        self._seed, self._reached = seed, []
        return self._observation(raw), {"is_success": False}

    def step(self, action):
        import torch

        action = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(len(ACTION_NAMES))
        if self._vla and self._before_reveal():
            action = torch.zeros_like(action)  # no-op phase: cue and empty table
        raw, reward, terminated, truncated, info = self.env.step(action)
        success = bool(info["success"][0])
        if self._vla:
            self._note_reached()
        terminated, truncated = bool(terminated) or success, bool(truncated)
        if (terminated or truncated) and self.outcome_log:
            self._log_outcome(success)
        return self._observation(raw), float(reward), terminated, truncated, {"is_success": success}

    def _before_reveal(self) -> bool:
        return int(self.unwrapped.elapsed_steps[0]) < int(self.unwrapped.reveal_step[0])

    def _note_reached(self) -> None:
        """Remember every cube the TCP came within the success radius of, in order (failure breakdown)."""
        if self._before_reveal():
            return
        state = self.unwrapped.expert_state()
        for key, position in state["cubes"].items():
            near = float((position - state["tcp"]).norm()) <= state["goal_thresh"]
            if near and key not in self._reached:
                self._reached.append(key)

    def outcome(self, success: bool) -> str:
        """success / right cube (reached first, not held still) / wrong cube (reached first) / no cube."""
        if success:
            return "success"
        if not self._reached:
            return "no cube"
        return "right cube" if self._reached[0] == self.unwrapped.expert_state()["target"] else "wrong cube"

    def _log_outcome(self, success: bool) -> None:
        line = {
            "seed": self._seed,
            "outcome": self.outcome(success) if self._vla else None,
            "success": success,
        }
        with open(self.outcome_log, "a") as file:
            file.write(json.dumps(line) + "\n")

    def expert_action(self, cube: int | None = None) -> np.ndarray:
        """The scripted expert, from privileged state: still until the cubes appear (the no-op phases),
        then straight to just above the target cube's centre (or ``cube``'s), slowing down to stop there."""
        if not self._vla:
            raise NotImplementedError(
                f"No scripted expert for {self.unwrapped.spec.id}; only RememberColor*-VLA-v0."
            )
        action = np.zeros(len(ACTION_NAMES), dtype=np.float32)
        if self._before_reveal():
            return action
        state = self.unwrapped.expert_state()
        goal = state["layout"][state["target"] if cube is None else cube].numpy().copy()
        goal[2] += state["cube_halfsize"] + 0.005  # fingertips just above the cube
        # pd_ee_delta_pose moves at most 0.1 m per step for an action of 1.
        action[:3] = np.clip((goal - state["tcp"].numpy()) / 0.1, -1.0, 1.0)
        return action


def make_mikasa_env(
    task: str,
    episode_length: int | None = None,
    wrist_camera: bool = False,
    control_mode: str = "pd_ee_delta_pose",
    outcome_log: str | None = None,
) -> LeRobotMikasa:
    """One Mikasa-Robo env on the CPU (physics and renderer) wrapped for LeRobot."""
    from .tasks import load_task_modules

    load_task_modules()
    if task not in gym.registry:
        raise ValueError(f"Unknown Mikasa-Robo task {task!r}; choose from {available_tasks()}.")
    kwargs = {} if episode_length is None else {"max_episode_steps": episode_length}
    env = gym.make(
        task,
        num_envs=1,
        obs_mode="rgb",
        render_mode="rgb_array",
        sim_backend="cpu",
        render_backend="cpu",
        control_mode=control_mode,
        robot_uids="panda_wristcam" if wrist_camera else "panda",
        **kwargs,
    )
    return LeRobotMikasa(env, wrist_camera=wrist_camera, outcome_log=outcome_log)


def available_tasks() -> list[str]:
    """Every task id this machine can load: the VLA protocol's and the 0.0.5 tasks whose modules ran."""
    from .tasks import VLA_TASKS

    return sorted(VLA_TASKS) + suite_task_ids()


def suite_task_ids() -> list[str]:
    """The 0.0.5 task ids (``*-v0``) whose modules loaded."""
    from mani_skill.utils.registration import REGISTERED_ENVS

    from .tasks import VLA_TASKS, load_task_modules

    loaded = {module.__name__ for module in load_task_modules().modules.values()}
    return sorted(
        name
        for name, spec in REGISTERED_ENVS.items()
        if spec.cls.__module__ in loaded and name not in VLA_TASKS
    )


@EnvConfig.register_subclass("mikasa")
@dataclass
class MikasaEnv(TaskEnvConfig):
    """``--env.type=mikasa`` (needs ``make mikasa``).

    task: a Mikasa-Robo task id, or several separated by commas: RememberColor{3,5,9}-VLA-v0 (the VLA
        protocol, see mikasa/tasks.py) or any 0.0.5 ``*-v0`` task that runs offline (``python -m
        lerobot_policy_memoryvla.envs.mikasa check`` lists them).
    fps: the control frequency of ManiSkill's Panda (20 Hz).
    episode_length: step limit (None: the task's own, 25 for the VLA tasks).
    wrist_camera: also observe the hand camera as ``observation.images.wrist`` (the Panda with wrist camera).
    control_mode: ManiSkill controller; the VLA protocol's is pd_ee_delta_pose (7-D, delta xyz/rpy, gripper).
    outcome_log: a file to which every finished episode appends one JSON line (seed, outcome: success /
        right cube / wrong cube / no cube), for the failure breakdown of the Mikasa-Robo benchmark.
    """

    state_names: ClassVar = STATE_NAMES
    action_names: ClassVar = ACTION_NAMES
    robot_type: ClassVar = "mikasa_robo"

    task: str | None = "RememberColor3-VLA-v0"
    fps: int = 20
    episode_length: int | None = None
    wrist_camera: bool = False
    control_mode: str = "pd_ee_delta_pose"
    outcome_log: str | None = None
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        if not self.task_names:
            raise ValueError("env.task is empty: name a Mikasa-Robo task, e.g. RememberColor3-VLA-v0.")
        cameras = ["top", "wrist"] if self.wrist_camera else ["top"]
        image = PolicyFeature(type=FeatureType.VISUAL, shape=(IMAGE_SIZE, IMAGE_SIZE, 3))
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(len(ACTION_NAMES),)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(len(STATE_NAMES),)),
        } | {f"pixels/{name}": image for name in cameras}
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE} | {
            f"pixels/{name}": f"{OBS_IMAGES}.{name}" for name in cameras
        }

    def make_env(self, task: str) -> LeRobotMikasa:
        return make_mikasa_env(
            task,
            episode_length=self.episode_length,
            wrist_camera=self.wrist_camera,
            control_mode=self.control_mode,
            outcome_log=self.outcome_log,
        )


def check_tasks(tasks: list[str] | None = None) -> dict[str, str]:
    """Try every task of the installed package (or ``tasks``) on this machine: make it, reset it, step it
    three times. Returns {task or module: "ok (N steps/s)" or why it cannot run}."""
    from .tasks import load_task_modules

    failures = {} if tasks else load_task_modules().failures
    report = {f"{name}.py": f"cannot load: {why}" for name, why in failures.items()}
    for task in tasks or available_tasks():
        try:
            env = make_mikasa_env(task)
            env.reset(seed=0)
            start = time.perf_counter()
            for _ in range(3):
                env.step(np.zeros(len(ACTION_NAMES), dtype=np.float32))
            report[task] = f"ok ({3 / (time.perf_counter() - start):.1f} steps/s)"
            env.close()
        except Exception as error:  # report every task, whatever stops it
            report[task] = f"fails: {type(error).__name__}: {str(error).splitlines()[0][:200]}"
    return report
