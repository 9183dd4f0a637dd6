"""LeRobot environment config for Mikasa-Robo 1.0.0 (``--env.type=mikasa``) and the Gymnasium wrapper it builds.

Each env is one of the suite's tasks made as its official VLA benchmark makes it (``suite.official_env``:
the Panda with wrist camera, ``pd_ee_delta_pose``, the no-op phase where 1.0.0's wrapper config applies
it, CPU physics and renderer). ``LeRobotMikasa`` turns it into the env lerobot-eval expects: numpy
observations ``{"pixels": {"top": ..., "wrist": ...}, "agent_pos": ...}`` named as in the Mikasa-Robo
project's LeRobot conversion (``observation.images.top`` = the base camera, ``observation.images.wrist``
= the hand camera, ``observation.state`` = the official ``proprio``: TCP xyz, roll-pitch-yaw, finger gap),
``info["is_success"]`` (success at any step so far, as the benchmark scores it), the task's own
instruction, and, unless ``end_on_success=False``, the episode ending at the first success (this changes
no success rate, only the time; the official benchmark runs every episode to its step limit).
"""

from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import gymnasium as gym
import numpy as np
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from ..common import TaskEnvConfig
from .experts import Reached, expert_action, touch_scene
from .suite import instruction, official_env, task_ids

IMAGE_SIZE = 128  # both Mikasa-Robo cameras render 128 x 128
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
OUTCOMES = ("success", "right target not held", "wrong target", "none reached")
# ShellGameTouch's mugs in the simulator's order (mug_left, mug_center, mug_right: cup_with_ball_number)
MUG_SLOTS = ("left", "middle", "right")


def told_instruction(slot: int) -> str:
    """A ShellGameTouch instruction that gives the answer: the mug (an index into MUG_SLOTS) to touch.
    Short: the official instruction and the answer together would not fit the ``cpu`` preset's prompt."""
    if not 0 <= slot < len(MUG_SLOTS):
        raise ValueError(f"slot must index MUG_SLOTS {MUG_SLOTS}; got {slot}")
    return f"Touch the {MUG_SLOTS[slot]} cup."


class LeRobotMikasa(gym.Wrapper):
    """One env under Mikasa-Robo 1.0.0's official stack (``suite.official_env``) as a LeRobot env; see the
    module docstring."""

    def __init__(
        self,
        env: gym.Env,
        task: str,
        wrist_camera: bool = False,
        end_on_success: bool = True,
        outcome_log: str | None = None,
        told_answer: bool = False,
    ):
        super().__init__(env)
        if told_answer and not task.startswith("ShellGameTouch"):
            raise ValueError(
                f"told_answer names the mug that hides the ball: ShellGameTouch only, not {task!r}."
            )
        self.told_answer = told_answer
        self.wrist_camera = wrist_camera
        self.end_on_success = end_on_success
        self.outcome_log = outcome_log
        self._instruction = instruction(task)
        self._max_episode_steps = int(env.max_episode_steps)  # lerobot-eval's rollout length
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
        self._seed: int | None = None
        self._frame = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
        self._reached = Reached()
        self._succeeded = False

    def task_description(self) -> str:
        if self.told_answer:  # the scene of the last reset
            return told_instruction(touch_scene(self.env).right)
        return self._instruction

    @property
    def task(self) -> str:
        return self.task_description()

    def _observation(self, raw: dict) -> dict:
        rgb = raw["rgb"][0].numpy()  # [128, 128, 6]: base camera, then hand camera
        pixels = {"top": rgb[..., :3]}
        if self.wrist_camera:
            pixels["wrist"] = rgb[..., 3:]
        self._frame = pixels["top"]
        return {"pixels": pixels, "agent_pos": raw["proprio"][0].numpy().astype(np.float32)}

    def render(self) -> np.ndarray:
        """The last top-camera frame, HWC uint8 (lerobot-eval's videos; ManiSkill's own render is batched)."""
        return self._frame

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        raw, _ = self.env.reset(seed=seed, options=options)
        self._seed, self._reached, self._succeeded = seed, Reached(), False
        return self._observation(raw), {"is_success": False}

    def step(self, action):
        import torch

        action = torch.as_tensor(np.asarray(action, dtype=np.float32)).reshape(len(ACTION_NAMES))
        raw, reward, _, truncated, info = self.env.step(action)
        self._succeeded |= bool(info["success"][0])  # the benchmark scores success at any step
        self._reached.note(self.env)
        # ManiSkill terminates at success; the benchmark plays on to the step limit (end_on_success=False).
        terminated, truncated = self.end_on_success and self._succeeded, bool(truncated)
        if (terminated or truncated) and self.outcome_log:
            self._log_outcome(self._succeeded)
        return self._observation(raw), float(reward), terminated, truncated, {"is_success": self._succeeded}

    def outcome(self, success: bool) -> str:
        """One of OUTCOMES for the episode so far (``experts.Reached``)."""
        return self._reached.outcome(self.env, success)

    def _log_outcome(self, success: bool) -> None:
        scene = touch_scene(self.env)  # acts_from: the step from which actions act (touch tasks)
        line = {"seed": self._seed, "outcome": self.outcome(success), "success": success}
        line["acts_from"] = None if scene is None else scene.acts_from
        with open(self.outcome_log, "a") as file:
            file.write(json.dumps(line) + "\n")

    def expert_action(self, candidate: int | None = None) -> np.ndarray:
        """The privileged scripted expert's action now (``mikasa/experts.py``)."""
        return expert_action(self.env, candidate)


def make_mikasa_env(
    task: str,
    episode_length: int | None = None,
    wrist_camera: bool = False,
    end_on_success: bool = True,
    outcome_log: str | None = None,
    told_answer: bool = False,
) -> LeRobotMikasa:
    """One Mikasa-Robo env on the CPU under the official protocol, wrapped for LeRobot."""
    return LeRobotMikasa(
        official_env(task, episode_length), task, wrist_camera, end_on_success, outcome_log, told_answer
    )


@EnvConfig.register_subclass("mikasa")
@dataclass
class MikasaEnv(TaskEnvConfig):
    """``--env.type=mikasa`` (needs ``make mikasa``).

    task: a Mikasa-Robo 1.0.0 task id, or several separated by commas: any ``*-VLA-v0`` task (``python -m
        lerobot_policy_memoryvla.envs.mikasa check`` says which run here) or an older ``-v0`` id of the
        paper's five tasks (ShellGameTouch-v0, InterceptMedium-v0, RememberColor{3,5,9}-v0).
    fps: the control frequency of ManiSkill's Panda (20 Hz).
    episode_length: step limit (None: the task's own: 30 for ShellGameTouch-VLA-v0, 60 for
        InterceptMedium-VLA-v0, 25 for RememberColor*-VLA-v0; 90, 90 and 60 for the older ids).
    wrist_camera: also observe the hand camera as ``observation.images.wrist`` (the official observation
        always renders it; this only says whether the policy gets it).
    end_on_success: end the episode at the first success (lerobot-eval's convention; the rate is the same
        as the benchmark's, which runs to the step limit). False records whole episodes, the holding still
        after success included.
    outcome_log: a file to which every finished episode appends one JSON line (seed, outcome: success /
        right target not held / wrong target / none reached; acts_from: the first step at which actions
        act, after the cue, for tasks with targets to touch), for the failure breakdown.
    told_answer: ShellGameTouch only: the instruction names the mug that hides the ball ("Touch the left
        cup."), so that nothing needs remembering. A policy trained and evaluated so bounds what a perfect
        memory of the cue could give it (``benchmarks/mikasa/memory_vs_none.py --told``).
    """

    state_names: ClassVar = STATE_NAMES
    action_names: ClassVar = ACTION_NAMES
    robot_type: ClassVar = "mikasa_robo"

    task: str | None = "ShellGameTouch-VLA-v0"
    fps: int = 20
    episode_length: int | None = None
    wrist_camera: bool = False
    end_on_success: bool = True
    outcome_log: str | None = None
    told_answer: bool = False
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        if not self.task_names:
            raise ValueError("env.task is empty: name a Mikasa-Robo task, e.g. ShellGameTouch-VLA-v0.")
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
            end_on_success=self.end_on_success,
            outcome_log=self.outcome_log,
            told_answer=self.told_answer,
        )


def check_tasks(tasks: list[str] | None = None) -> dict[str, str]:
    """Try every task of the installed suite (or ``tasks``) on this machine: make it, reset it, step it
    three times. Returns {task: "runs (N steps/s)" or "does not run: why"}."""
    report = {}
    for task in tasks or task_ids():
        try:
            env = make_mikasa_env(task)
            env.reset(seed=0)
            start = time.perf_counter()
            for _ in range(3):
                env.step(np.zeros(len(ACTION_NAMES), dtype=np.float32))
            report[task] = f"runs ({3 / (time.perf_counter() - start):.1f} steps/s)"
            env.close()
        except Exception as error:  # report every task, whatever stops it
            report[task] = f"does not run: {reason(error)}"
    return report


def reason(error: Exception) -> str:
    """Why a task failed, in one line: the missing file when that is it (1.0.0's wheel lacks some)."""
    message = str(error).splitlines()[0] if str(error) else ""
    missing = re.search(r"No such file or directory \[(.+?)\]", message)
    if missing:
        path = Path(missing.group(1))
        inside = path.parts.index("site-packages") if "site-packages" in path.parts else len(path.parts) - 1
        return f"missing {Path(*path.parts[inside + 1 :])} (not in the installed package)"
    return f"{type(error).__name__}: {message[:200]}"
