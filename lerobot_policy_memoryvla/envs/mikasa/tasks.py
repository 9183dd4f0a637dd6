"""Mikasa-Robo tasks from the PyPI release of ``mikasa-robo-suite``, and the VLA protocol of RememberColor.

Two facts about the package registry shape this module (both measured, see docs/mikasa.md):

* PyPI holds ``mikasa-robo-suite`` 0.0.5, written for ManiSkill 3.0.0b15; the registry's only ManiSkill is
  3.0.1. Importing the package runs an ``__init__`` that imports every task module, and six of them import
  ``mani_skill.agents.robots.xmate3``, which 3.0.1 no longer has, so ``import mikasa_robo_suite`` fails.
  ``load_task_modules`` therefore executes each task module on its own and records which fail and why.
* 0.0.5 has no ``-VLA-v0`` tasks (they came with the GitHub release 1.0), and its ``RememberColor*-v0``
  never shows the cubes again after the delay: its ``evaluate`` parks them 1000 m up and then "restores"
  the pose they had at the start of the same call, so from step 10 they fall from the sky for the rest of
  the episode. ``RememberColorVLA`` keeps the 0.0.5 scene (table, Panda, cubes, colours, camera, success
  and reward) and stages the three phases the way the published VLA protocol describes them: the target
  cube alone in the centre for 1-5 steps (the cue), an empty table for 1-5 steps, then every cube at a
  spread-out random position until the end of the 25-step episode; the phase lengths are drawn per episode.

The privileged state a scripted expert needs is exposed by ``RememberColorVLA.expert_state``.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import torch

PACKAGE = "mikasa-robo-suite"
LANGUAGE_INSTRUCTION = "Observe the cube's color, wait, then touch the cube of the same color."
VLA_EPISODE_STEPS = 25  # the VLA protocol's episode length for RememberColor (0.0.5's v0: 60)
CUE_STEPS = (1, 5)  # inclusive range of steps the target cube is shown
EMPTY_STEPS = (1, 5)  # inclusive range of steps the table is empty before every cube appears
SPREAD = 2.0  # RememberColor3: lateral gaps between the cubes, scaled from 0.0.5's 0.1 m
HIDDEN_Z = 10.0  # where hidden cubes wait, far above the camera's view


@dataclass(frozen=True)
class TaskModules:
    """The task modules of the installed package that ran, and why the others did not."""

    modules: dict[str, ModuleType]
    failures: dict[str, str]


_LOADED: TaskModules | None = None


def use_vulkan_driver_of_venv() -> None:
    """Point Vulkan at the software driver ``make mikasa`` unpacked into the venv (``<venv>/vulkan``),
    unless the user chose a driver (``VK_ICD_FILENAMES`` set) or there is none there (a GPU machine)."""
    icd = Path(sys.prefix) / "vulkan" / "lvp_icd.json"
    if "VK_ICD_FILENAMES" not in os.environ and icd.is_file():
        os.environ["VK_ICD_FILENAMES"] = str(icd)


def load_task_modules() -> TaskModules:
    """Execute every ``mikasa_robo_suite/memory_envs/*.py`` of the installed package, each on its own (see
    the module docstring); their ``@register_env`` decorators register the tasks with ManiSkill and Gym."""
    global _LOADED
    if _LOADED is not None:
        return _LOADED
    try:
        folder = Path(importlib.metadata.distribution(PACKAGE).locate_file("mikasa_robo_suite/memory_envs"))
    except importlib.metadata.PackageNotFoundError as error:
        raise ImportError(
            f"{PACKAGE} is not installed: run `make mikasa` (it installs ManiSkill, SAPIEN and the suite "
            "into .venv, with a software Vulkan driver)."
        ) from error
    use_vulkan_driver_of_venv()
    import mani_skill.envs  # noqa: F401  (ManiSkill's own tasks and registry come first)

    modules, failures = {}, {}
    for path in sorted(folder.glob("*.py")):
        if path.stem == "__init__":
            continue
        name = f"mikasa_robo_suite.memory_envs.{path.stem}"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except Exception as error:  # a module of the pinned release that this ManiSkill cannot run
            del sys.modules[name]
            failures[path.stem] = f"{type(error).__name__}: {error}"
            continue
        modules[path.stem] = module
    if "remember_color" not in modules:
        raise ImportError(
            f"{PACKAGE}'s remember_color.py does not run here: {failures.get('remember_color')}"
        )
    _LOADED = TaskModules(modules, failures)
    _register_vla_tasks(modules["remember_color"])
    return _LOADED


def _register_vla_tasks(remember_color: ModuleType) -> None:
    """Define ``RememberColorVLA`` on the installed scene class and register RememberColor{3,5,9}-VLA-v0."""
    from mani_skill.utils.registration import register_env

    class RememberColorVLA(remember_color.RememberColorBaseEnv):
        """RememberColor with the VLA protocol's phases (module docstring); success as in 0.0.5: the TCP
        within ``GOAL_THRESH`` of the target cube and the arm static."""

        def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
            super()._initialize_episode(env_idx, options)  # colours, layout, robot (seeded by ManiSkill)
            if "target" in options:  # reset(options={"target": k}): the same episode with cube k as the cue
                self.true_color_indices[env_idx] = int(options["target"])
            b = len(env_idx)
            if not hasattr(self, "cue_end"):
                self.cue_end = torch.zeros(self.num_envs, dtype=torch.int64)
                self.reveal_step = torch.zeros(self.num_envs, dtype=torch.int64)
            cue = torch.randint(CUE_STEPS[0], CUE_STEPS[1] + 1, (b,))
            empty = torch.randint(EMPTY_STEPS[0], EMPTY_STEPS[1] + 1, (b,))
            self.cue_end[env_idx] = cue
            self.reveal_step[env_idx] = cue + empty
            if self.COLORS == 3:  # further apart, so that touching one cube is not touching its neighbour
                for key in self.initial_poses:
                    self.initial_poses[key][env_idx, 1] *= SPREAD
            self.layout = {key: pose.clone() for key, pose in self.initial_poses.items()}  # [num_envs, 3]

        def _stage(self) -> None:
            """Put each cube where the current phase wants it; from the reveal on, physics moves them."""
            t = self.elapsed_steps.to(torch.int64)  # [B]
            cue = t < self.cue_end
            empty = (t >= self.cue_end) & (t < self.reveal_step)
            reveal = t == self.reveal_step
            staged = cue | empty | reveal
            if not bool(staged.any()):
                return
            for key, cube in self.cubes.items():
                target = self.true_color_indices.to(torch.int64) == key
                pose = cube.pose.raw_pose.clone()  # [B, 7]
                pose[staged, 3:] = torch.tensor([1.0, 0.0, 0.0, 0.0])
                pose[staged, :3] = self.layout[key][staged]
                pose[cue & target, :3] = self.center_pose[0]
                pose[(cue & ~target) | empty, 2] = HIDDEN_Z + key  # one height per cube: no collisions
                cube.pose = pose
                cube.set_linear_velocity(torch.where(staged[:, None], 0.0, cube.linear_velocity))
                cube.set_angular_velocity(torch.where(staged[:, None], 0.0, cube.angular_velocity))

        def evaluate(self):
            self._stage()
            self.masks = {key: (self.true_color_indices == key).unsqueeze(-1) for key in self.cubes}
            target_pos = sum(cube.pose.p * self.masks[key] for key, cube in self.cubes.items())  # [B, 3]
            self.obj_to_goal_pos = target_pos - self.agent.tcp.pose.p  # read by 0.0.5's dense reward
            placed = torch.linalg.norm(self.obj_to_goal_pos, dim=1) <= self.GOAL_THRESH
            static = self.agent.is_static(0.2)
            return {
                "obj_to_goal_pos": self.obj_to_goal_pos,
                "is_obj_placed": placed,
                "is_robot_static": static,
                "success": placed & static & (self.elapsed_steps >= self.reveal_step),
                "oracle_info": self.true_color_indices,
            }

        def expert_state(self) -> dict:
            """Privileged state of env row 0: target index, cube positions, TCP position, phase steps."""
            return {
                "target": int(self.true_color_indices[0]),
                "cubes": {key: cube.pose.p[0].clone() for key, cube in self.cubes.items()},
                "layout": {key: pose[0].clone() for key, pose in self.layout.items()},
                "tcp": self.agent.tcp.pose.p[0].clone(),
                "step": int(self.elapsed_steps[0]),
                "reveal_step": int(self.reveal_step[0]),
                "goal_thresh": float(self.GOAL_THRESH),
                "cube_halfsize": float(self.CUBE_HALFSIZE),
            }

    for colors in (3, 5, 9):
        name = f"RememberColor{colors}-VLA-v0"
        cls = type(f"RememberColor{colors}VLA", (RememberColorVLA,), {"COLORS": colors})
        register_env(name, max_episode_steps=VLA_EPISODE_STEPS)(cls)
        VLA_TASKS[name] = cls


VLA_TASKS: dict[str, type] = {}  # filled by load_task_modules
