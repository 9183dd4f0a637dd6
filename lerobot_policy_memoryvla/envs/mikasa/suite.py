"""Mikasa-Robo 1.0.0 as published: its task ids, its official VLA wrapper stack, and where it finds its
assets on this machine.

``mikasa-robo-suite`` 1.0.0 declares ``Requires-Python <3.12`` and pins torch 2.2 and gymnasium 0.29;
``make mikasa`` installs it with ``--no-deps --ignore-requires-python`` beside ManiSkill 3.0.1. Two facts
about running it under LeRobot shape this module:

* The official stack (``mikasa_robo_suite.vla.utils.apply_wrappers``) builds an inner
  ``StateOnlyTensorToDictWrapper`` around the raw env and reads ``device`` through it, which gymnasium 0.29
  forwarded to the wrapped env and gymnasium 1.x (LeRobot's) does not. ``load_suite`` gives that one class
  the old forwarding (``_forward_public_attributes``); nothing else of the stack is changed.
* ShellGame* build three YCB mugs (``ycb:025_mug``) that ManiSkill downloads from the hub on first use.
  ``make mikasa`` puts them in ``<venv>/maniskill`` (from ManiSkill's own download, or a folder you give
  it); ``use_assets_of_venv`` points ``MS_ASSET_DIR`` there when you have not set it (the package's
  ``__init__`` calls it, before anything can import ManiSkill through this module).

Tasks: every ``*-VLA-v0`` id 1.0.0 registers (97), plus the older ``-v0`` ids of the MemoryVLA paper's five
tasks (``LEGACY_TASKS``), which 1.0.0 keeps in ``mikasa_robo_suite.rl``. A task of 1.0.0's
``VLA_WRAPPER_CONFIGS`` (90 of the 97) gets its official stack; the others (ShellGamePick and
BatteriesChecker*-9/12/15, registered without a wrapper config) and the older ids get the same observation
wrappers without a no-op phase, and their own step limits.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import sys
from pathlib import Path

import gymnasium as gym

PACKAGE = "mikasa-robo-suite"
VERSION = "1.0.0"
# The paper's five Mikasa-Robo tasks, in its table's order, and the older ids of the same tasks.
PAPER_TASKS = (
    "ShellGameTouch-VLA-v0",
    "InterceptMedium-VLA-v0",
    "RememberColor3-VLA-v0",
    "RememberColor5-VLA-v0",
    "RememberColor9-VLA-v0",
)
LEGACY_TASKS = tuple(task.replace("-VLA-v0", "-v0") for task in PAPER_TASKS)
# The mug's files as ManiSkill 3.0.1 reads them, under $MS_ASSET_DIR/data/assets/ (the Makefile's MUG_FILES).
MUG_FILES = tuple(
    f"mani_skill2_ycb/{name}"
    for name in (
        "info_pick_v0.json",
        "models/025_mug/textured.obj",
        "models/025_mug/textured.mtl",
        "models/025_mug/texture_map.jpg",
        "models/025_mug/collision.ply",
    )
)


def venv_asset_dir() -> Path:
    """Where ``make mikasa`` puts the simulator's downloadable assets: ``<venv>/maniskill``."""
    return Path(sys.prefix) / "maniskill"


def use_assets_of_venv() -> None:
    """Point ManiSkill at ``<venv>/maniskill`` unless ``MS_ASSET_DIR`` is set. ManiSkill reads the variable
    once, when it is first imported, so this runs before that."""
    if "MS_ASSET_DIR" not in os.environ and venv_asset_dir().is_dir():
        os.environ["MS_ASSET_DIR"] = str(venv_asset_dir())


def use_vulkan_driver_of_venv() -> None:
    """Point Vulkan at the software driver ``make mikasa`` unpacked into the venv (``<venv>/vulkan``),
    unless the user chose a driver (``VK_ICD_FILENAMES`` set) or there is none there (a GPU machine)."""
    icd = Path(sys.prefix) / "vulkan" / "lvp_icd.json"
    if "VK_ICD_FILENAMES" not in os.environ and icd.is_file():
        os.environ["VK_ICD_FILENAMES"] = str(icd)


def missing_mug_files() -> list[str]:
    """The mug files ManiSkill will not find (ShellGame* cannot run without them)."""
    load_suite()
    from mani_skill import ASSET_DIR

    return [
        str(ASSET_DIR / "assets" / name) for name in MUG_FILES if not (ASSET_DIR / "assets" / name).is_file()
    ]


def _forward_public_attributes(self, name: str):
    """gymnasium 0.29's ``Wrapper.__getattr__``: a public attribute the wrapper lacks is the wrapped env's."""
    if name.startswith("_"):
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")
    return getattr(self.env, name)


@functools.cache
def load_suite() -> dict:
    """Import 1.0.0 (registering its tasks with ManiSkill and Gymnasium) and return its
    ``VLA_WRAPPER_CONFIGS`` (task id -> the wrapper choices of the official protocol) for the VLA tasks
    that have one."""
    try:
        version = importlib.metadata.version(PACKAGE)
    except importlib.metadata.PackageNotFoundError as error:
        raise ImportError(f"{PACKAGE} is not installed: run `make mikasa`.") from error
    if version != VERSION:
        raise ImportError(f"{PACKAGE} {version} is installed; this plugin runs {VERSION}: run `make mikasa`.")
    import baselines.ppo.ppo_memtasks as ppo  # the wheel's second package, home of the observation wrapper
    import mikasa_robo_suite.rl.memory_envs  # noqa: F401  (the older -v0 ids)
    import mikasa_robo_suite.vla.memory_envs  # noqa: F401  (the -VLA-v0 ids)
    from mikasa_robo_suite.vla.utils.apply_wrappers import VLA_WRAPPER_CONFIGS

    ppo.StateOnlyTensorToDictWrapper.__getattr__ = _forward_public_attributes
    return VLA_WRAPPER_CONFIGS


def task_ids() -> list[str]:
    """Every task ``--env.type=mikasa`` accepts: 1.0.0's VLA tasks (those with an official wrapper config
    first, in its order), then the five older ids."""
    configs = load_suite()
    from mani_skill.utils.registration import REGISTERED_ENVS

    registered = [
        name
        for name, spec in REGISTERED_ENVS.items()
        if name.endswith("-VLA-v0") and spec.cls.__module__.startswith("mikasa_robo_suite.vla")
    ]
    return list(configs) + [name for name in registered if name not in configs] + list(LEGACY_TASKS)


def instruction(task: str) -> str:
    """The task's language instruction. An older ``-v0`` id takes its VLA twin's; a task without one
    (1.0.0's Rotate*) is named by its id."""
    load_suite()
    from mani_skill.utils.registration import REGISTERED_ENVS

    twin = task if task.endswith("-VLA-v0") else task.replace("-v0", "-VLA-v0")
    return getattr(REGISTERED_ENVS[twin].cls, "LANGUAGE_INSTRUCTION", task)


def simulator(task: str, obs_mode: str = "rgb", episode_length: int | None = None, **overrides) -> gym.Env:
    """The bare ManiSkill env of ``task`` (one env, CPU physics and renderer) with the official benchmark's
    settings (``vla/benchmarking.py``: ``pd_ee_delta_pose``, ``normalized_dense`` reward, the Panda with
    wrist camera); ``overrides`` replace any of them."""
    if task not in task_ids():
        raise ValueError(
            f"Unknown Mikasa-Robo task {task!r}: one of 1.0.0's VLA tasks (`python -m "
            f"lerobot_policy_memoryvla.envs.mikasa check` lists them) or {', '.join(LEGACY_TASKS)}."
        )
    if "ShellGame" in task and (missing := missing_mug_files()):
        raise FileNotFoundError(
            f"{task} needs ManiSkill's YCB mug; missing: {', '.join(missing)}. Run `make mikasa` (with "
            "internet it downloads ManiSkill's `ycb` assets; offline give it a copy: `make mikasa "
            "YCB_DIR=/path/to/mani_skill2_ycb`)."
        )
    settings = {
        "num_envs": 1,
        "obs_mode": obs_mode,
        "control_mode": "pd_ee_delta_pose",
        "reward_mode": "normalized_dense",
        "render_mode": "rgb_array",
        "sim_backend": "cpu",
        "render_backend": "cpu",
        "robot_uids": "panda_wristcam",
        # One scene for every episode: the official single env rebuilds it at each reset (reconfiguration
        # every episode) only to draw the same models again; ManiSkill reseeds after rebuilding, so the
        # episodes of a seed are the same either way (tests/test_mikasa.py checks it).
        "reconfiguration_freq": 0,
    }
    if episode_length is not None:
        settings["max_episode_steps"] = episode_length
    return gym.make(task, **(settings | overrides))


def official_env(task: str, episode_length: int | None = None) -> gym.Env:
    """``simulator(task)`` under the official wrapper stack without video overlays: observations
    ``{"rgb": [1, 128, 128, 6] uint8 (base camera, hand camera), "proprio": [1, 7]}``."""
    configs = load_suite()
    env = simulator(task, episode_length=episode_length)
    if task in configs:
        from mikasa_robo_suite.vla.utils.apply_wrappers import apply_mikasa_vla_wrappers

        return apply_mikasa_vla_wrappers(env, include_overlays=False)
    # No official config (an older id, or a VLA task registered without one): the observation part of the
    # same stack, without a no-op phase.
    import baselines.ppo.ppo_memtasks as ppo
    from mani_skill.utils import gym_utils
    from mikasa_robo_suite.vla.utils.wrappers import ConvertJointsToEEFXyzRpyGripperWrapper

    steps = gym_utils.find_max_episode_steps_value(env)
    env = ppo.StateOnlyTensorToDictWrapper(env)
    env = ppo.FlattenRGBDObservationWrapper(
        env, rgb=True, depth=False, state=False, oracle=False, joints=True
    )
    env = ConvertJointsToEEFXyzRpyGripperWrapper(env)
    env.max_episode_steps = steps
    return env
