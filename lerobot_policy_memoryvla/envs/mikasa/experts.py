"""Privileged scripted experts for the MemoryVLA paper's Mikasa-Robo tasks, and what the failure breakdown
reads, both from 1.0.0's simulator state (env row 0).

* Touch tasks (ShellGameTouch, RememberColor3/5/9): ``TouchScene`` names the candidates (the three mugs; the
  cubes), the right one (``cup_with_ball_number``; ``true_color_indices``), the step from which actions act
  (after the cue, plus the empty phase for RememberColor: ``cue_steps_per_env``, ``empty_steps_per_env``)
  and the success radius. The expert stands still until then and moves the TCP straight to a point just
  above the right candidate, slowing down to stop there (success needs the arm static).

* InterceptMedium: the ball rolls along +y from y < -0.65 m, further than the arm reaches; the goal lies
  0.2 m to its +x side. The expert closes the gripper, waits low beside the ball's path at the intercept
  line ``INTERCEPT_Y`` (the ball passes it), then pushes the ball's side from where the ball will be two
  steps on, along the line to the goal, and lifts away once the ball is past the goal's x or nearly at its
  y. Meeting the ball head-on knocks it back; this side push keeps most of its speed.

``pd_ee_delta_pose`` moves the TCP by at most 0.1 m per step for an action of 1, so an xyz error ``e``
maps to the action ``e / 0.1``, clipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

ACTION_DIM = 7  # dx, dy, dz, droll, dpitch, dyaw, gripper
STEP_METRES = 0.1  # pd_ee_delta_pose: the TCP displacement of a unit action
MUG_HOVER = 0.07  # the expert's TCP height above a mug's pose (success: within 0.08 m of it)
CUBE_HOVER = 0.03  # ... above a cube's centre (success: within 0.05 m of it; 0.025 brushed the cube)
# InterceptMedium's pusher, tuned by hand on the first evaluation seeds (a push depth of 0.025 or 0.015
# instead of PUSH_DEPTH lost a quarter or a half of the episodes): the TCP's height over the table (the
# ball's centre is at 0.02), the intercept line, the TCP's distance from the ball's centre when it touches
# (ball radius 0.02 plus the closed fingers' half width and a margin), how far into that the push aims.
PUSH_HEIGHT = 0.025
INTERCEPT_Y = -0.35
PUSH_REACH = 0.045
PUSH_DEPTH = 0.02


@dataclass(frozen=True)
class TouchScene:
    """A touch task's candidates (id -> position [3], now), the right one, the first step at which actions
    act, the success radius, and the expert's height above the right candidate."""

    candidates: dict[int, np.ndarray]
    right: int
    acts_from: int
    tcp: np.ndarray
    radius: float
    hover: float


def touch_scene(env: gym.Env) -> TouchScene | None:
    """The ``TouchScene`` of a ShellGameTouch or RememberColor3/5/9 env (VLA or older id); None for any
    other task."""
    sim = env.unwrapped
    family = sim.spec.id.split("-")[0]
    tcp = sim.agent.tcp.pose.p[0].numpy().astype(np.float64)
    if family == "ShellGameTouch":
        mugs = (sim.mug_left, sim.mug_center, sim.mug_right)
        return TouchScene(
            candidates={i: mug.pose.p[0].numpy().astype(np.float64) for i, mug in enumerate(mugs)},
            right=int(sim.cup_with_ball_number[0]),
            acts_from=int(sim.cue_steps_per_env[0]) if hasattr(sim, "cue_steps_per_env") else sim.TIME_OFFSET,
            tcp=tcp,
            radius=float(sim.GOAL_THRESH),
            hover=MUG_HOVER,
        )
    if family in ("RememberColor3", "RememberColor5", "RememberColor9"):
        if hasattr(sim, "cue_steps_per_env"):
            acts_from = int(sim.cue_steps_per_env[0] + sim.empty_steps_per_env[0])
        else:
            acts_from = sim.TIME_OFFSET + sim.DELTA_TIME + 1
        return TouchScene(
            candidates={key: cube.pose.p[0].numpy().astype(np.float64) for key, cube in sim.cubes.items()},
            right=int(sim.true_color_indices[0]),
            acts_from=acts_from,
            tcp=tcp,
            radius=float(sim.GOAL_THRESH),
            hover=CUBE_HOVER,
        )
    return None


def _towards(tcp: np.ndarray, goal: np.ndarray) -> np.ndarray:
    action = np.zeros(ACTION_DIM, dtype=np.float32)
    action[:3] = np.clip((goal - tcp) / STEP_METRES, -1.0, 1.0)
    return action


def touch_action(scene: TouchScene, step: int, candidate: int | None = None) -> np.ndarray:
    """Still until actions act, then to just above the right candidate (or ``candidate``)."""
    if step < scene.acts_from:
        return np.zeros(ACTION_DIM, dtype=np.float32)
    goal = scene.candidates[scene.right if candidate is None else candidate].copy()
    goal[2] += scene.hover
    return _towards(scene.tcp, goal)


def intercept_action(env: gym.Env) -> np.ndarray:
    """InterceptMedium: wait beside the ball's path, push it towards the goal, lift away (module doc)."""
    sim = env.unwrapped
    dt = float(sim.control_timestep)
    tcp = sim.agent.tcp.pose.p[0].numpy().astype(np.float64)
    ball = sim.ball.pose.p[0].numpy().astype(np.float64)
    velocity = sim.ball.linear_velocity[0].numpy().astype(np.float64)
    target = sim.goal_region.pose.p[0].numpy().astype(np.float64)
    speed_y = max(velocity[1], 0.1)  # the ball rolls along +y
    if (target[1] - ball[1]) / speed_y < 0.15 or ball[0] > target[0] - 0.03:  # on its way: lift away
        goal = np.array([tcp[0] - 0.05, tcp[1], 0.2])
    elif ball[1] < INTERCEPT_Y - 0.06:  # not there yet: wait beside where it will cross the line
        crossing_x = ball[0] + velocity[0] * (INTERCEPT_Y - ball[1]) / speed_y
        goal = np.array([crossing_x - PUSH_REACH - 0.03, INTERCEPT_Y, PUSH_HEIGHT])
        if np.linalg.norm(goal[:2] - tcp[:2]) > 0.06:  # travel above the table, come down near the line
            goal[2] += 0.08
    else:  # push along the line from the ball's next position to the goal
        ahead = ball + 2 * dt * velocity
        line = (target[:2] - ahead[:2]) / np.linalg.norm(target[:2] - ahead[:2])
        goal = np.array([*(ahead[:2] - (PUSH_REACH - PUSH_DEPTH) * line), PUSH_HEIGHT])
    action = _towards(tcp, goal)
    action[6] = -1.0  # gripper closed: a compact pusher
    return action


def expert_action(env: gym.Env, candidate: int | None = None) -> np.ndarray:
    """The scripted expert's action for the env's current state (``candidate``: touch that one instead of
    the right one, for tests and probes)."""
    scene = touch_scene(env)
    if scene is not None:
        return touch_action(scene, int(env.unwrapped.elapsed_steps[0]), candidate)
    if env.unwrapped.spec.id.startswith("InterceptMedium-"):
        return intercept_action(env)
    raise NotImplementedError(
        f"No scripted expert for {env.unwrapped.spec.id}: only ShellGameTouch, InterceptMedium and "
        "RememberColor3/5/9."
    )


class Reached:
    """The failure breakdown of one episode: the candidates the TCP came within the success radius of once
    actions act, in the order it first did. ``note(env)`` after each step; ``outcome(env, success)`` at
    the end."""

    def __init__(self):
        self.order: list[int] = []

    def note(self, env: gym.Env) -> None:
        scene = touch_scene(env)
        if scene is None or int(env.unwrapped.elapsed_steps[0]) < scene.acts_from:
            return
        near = [
            key for key, xyz in scene.candidates.items() if np.linalg.norm(xyz - scene.tcp) <= scene.radius
        ]
        self.order += [key for key in near if key not in self.order]

    def outcome(self, env: gym.Env, success: bool) -> str:
        """success; right target not held (reached first, but not still there or a mug moved); wrong target
        (reached first); none reached. A task without candidates: success or failure."""
        scene = touch_scene(env)
        if success:
            return "success"
        if scene is None:
            return "failure"
        if not self.order:
            return "none reached"
        return "right target not held" if self.order[0] == scene.right else "wrong target"
