"""Non-Markovian tabletop tasks rendered with PIL: none can be solved from the current frame alone.

A top-down 2-D table, coordinates in [-1, 1]^2. The agent is an end effector moved by the arm
convention of LIBERO/Bridge: action = [dx, dy, dz, droll, dpitch, dyaw, gripper] in [-1, 1] (dz and the
rotations are unused and ignored), the gripper closes when action[6] > 0.5. Observations are
``{"pixels": uint8 [S, S, 3], "agent_pos": float32 [8]}`` with the state laid out like LIBERO's
(eef xyz, eef rotation, two gripper fingers); the state never reveals the hidden cue.

* ShellGame: a ball is shown under one of 3 cups, the cups close; touch (reach) the cup that holds it.
* PushButtons: press (close the gripper on) N coloured buttons in the instructed order; after each press
  the agent is put back home and held there; a pressed button looks exactly like an unpressed one.
* RememberColor-{3,5,9}: a cube is shown, then hidden; later 3/5/9 cubes appear on an arc around the
  agent; touch (reach) the one of the colour shown.

Touching the wrong object ends the episode as a failure.

Only memory can solve them, also for policies that execute action chunks: before the choice (during the cue
and the delay) and for ``hold_steps`` after each button press the agent is held where it is and its actions
are ignored (no-op phases), so neither its body nor a chunk planned while the cue was visible can carry
the answer. With the default cue and delay of 4 steps, no chunk of up to 8 actions planned while the cue was
visible is executed in the choice phase, and none is averaged by an action ensemble of horizon up to 5
(``experiment.check_no_chunk_leak``, which the experiment scripts run against the policy's settings). The settings every
piece of the suite shares (tasks, recorder, env config, experiments) live in one place: ``SuiteSettings``.

Each task has a scripted expert (``expert_action``) with small noise and a cue-blind variant of it
(``expert_action(blind=True)``), which plays like the expert but guesses whatever it could only know
from history: it is the reference "policy that ignores history" and performs at chance.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from PIL import Image, ImageDraw

STEP_SIZE = 0.12  # table units moved per unit of dx / dy
AGENT_START = np.array([0.0, -0.7])
AGENT_RADIUS = 0.08
TABLE = (200, 200, 200)
COLORS = {
    "red": (220, 30, 30),
    "green": (30, 170, 40),
    "blue": (30, 70, 220),
    "yellow": (235, 215, 30),
    "magenta": (210, 40, 200),
    "cyan": (40, 210, 220),
    "orange": (245, 140, 20),
    "purple": (110, 40, 150),
    "white": (255, 255, 255),
}


@dataclass(frozen=True)
class SuiteSettings:
    """image_size: side of the rendered frame; cue_steps: steps the cue is shown; delay_steps: steps between
    the cue and the choice (no-op); hold_steps: no-op steps at home after each PushButtons press."""

    image_size: int = 64
    cue_steps: int = 4
    delay_steps: int = 4
    hold_steps: int = 8

    def task_kwargs(self) -> dict[str, int]:
        return asdict(self)


DEFAULTS = SuiteSettings()

# Button slots on a jittered 3x3 grid in the far half of the table.
GRID = np.array([(x, y) for y in (0.65, 0.3, -0.05) for x in (-0.6, 0.0, 0.6)])


class MemoryTask(gym.Env):
    """Shared agent, rendering, expert and bookkeeping; subclasses define the layout and the rules."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    max_steps = 100  # the step limit (choice tasks: counted from the choice, see time_limit)
    touch_radius = 0.1  # an object counts as touched when the agent's centre is this close to its centre
    touch_by_contact = True  # reaching an object touches it; False: the gripper must close on it

    def __init__(
        self,
        image_size: int = DEFAULTS.image_size,
        cue_steps: int = DEFAULTS.cue_steps,
        delay_steps: int = DEFAULTS.delay_steps,
        hold_steps: int = DEFAULTS.hold_steps,
        expert_noise: float = 0.05,
        render_mode: str = "rgb_array",
    ):
        if render_mode != "rgb_array":
            raise ValueError(f"Only render_mode='rgb_array' is supported, got {render_mode!r}.")
        if cue_steps < 1 or delay_steps < 0 or hold_steps < 0:
            raise ValueError(
                f"Need cue_steps >= 1, delay_steps >= 0 and hold_steps >= 0, got {cue_steps}, {delay_steps} "
                f"and {hold_steps}."
            )
        self.render_mode = render_mode
        self.image_size, self.cue_steps, self.delay_steps = image_size, cue_steps, delay_steps
        self.hold_steps = hold_steps
        self.expert_noise = expert_noise
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8),
                "agent_pos": spaces.Box(-np.inf, np.inf, (8,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (7,), dtype=np.float32)

    # Episode bookkeeping ------------------------------------------------------------------------------

    @classmethod
    def time_limit(cls, settings: SuiteSettings) -> int:
        """Steps per episode under ``settings``."""
        return cls.max_steps

    @property
    def choice_start(self) -> int:
        """First step at which the hidden information matters (cue and delay are over)."""
        return self.cue_steps + self.delay_steps

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """``options={"answer": i}`` fixes the hidden answer of a choice task (everything else stays as
        the seed draws it): how the tests check that nothing but the cue shows it."""
        super().reset(seed=seed)
        self.step_count = 0
        self.agent = AGENT_START.copy()
        self.gripper = 0.0
        self.success = False
        self.expert_rng = np.random.default_rng(self.np_random.integers(2**32))
        self._blind_guess = None
        self._setup()
        if options and "answer" in options:
            self._force_answer(int(options["answer"]))
        return self._observation(), {"is_success": False}

    def frozen(self) -> bool:
        """Whether this step is a no-op phase: the agent stays where it is whatever the action."""
        return False

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[:7], -1.0, 1.0)
        if not self.frozen():
            self.agent = np.clip(self.agent + STEP_SIZE * action[:2], -1.0, 1.0)
            self.gripper = float(action[6] > 0.5)
        terminated = (self.touch_by_contact or bool(self.gripper)) and self._touch()
        self.step_count += 1
        return self._observation(), float(self.success), terminated, False, {"is_success": self.success}

    def task_description(self) -> str:
        return self.instruction

    @property
    def task(self) -> str:
        return self.instruction

    def _touched(self, positions: np.ndarray) -> int | None:
        """Index of the object under the agent, if any."""
        distances = np.linalg.norm(positions - self.agent, axis=1)
        nearest = int(distances.argmin())
        return nearest if distances[nearest] < self.touch_radius else None

    # Observation --------------------------------------------------------------------------------------

    def _observation(self) -> dict[str, np.ndarray]:
        state = np.array([*self.agent, 0.0, 0.0, 0.0, 0.0, self.gripper, -self.gripper], dtype=np.float32)
        return {"pixels": self.render(), "agent_pos": state}

    def _pixel(self, xy) -> tuple[float, float]:
        return (xy[0] + 1) / 2 * self.image_size, (1 - xy[1]) / 2 * self.image_size

    def _disc(self, draw, xy, radius, fill=None, outline=None, width=1):
        x, y = self._pixel(xy)
        r = radius / 2 * self.image_size
        draw.ellipse([x - r, y - r, x + r, y + r], fill=fill, outline=outline, width=width)

    def _square(self, draw, xy, half, fill):
        x, y = self._pixel(xy)
        h = half / 2 * self.image_size
        draw.rectangle([x - h, y - h, x + h, y + h], fill=fill)

    def render(self) -> np.ndarray:
        image = Image.new("RGB", (self.image_size, self.image_size), TABLE)
        draw = ImageDraw.Draw(image)
        self._draw_objects(draw)
        # The end effector: a black disc (high contrast on every object), a white core when closed.
        self._disc(draw, self.agent, AGENT_RADIUS, fill=(0, 0, 0))
        if self.gripper:
            self._disc(draw, self.agent, AGENT_RADIUS / 2, fill=(255, 255, 255))
        return np.asarray(image, dtype=np.uint8)

    # Expert -------------------------------------------------------------------------------------------

    def expert_action(self, blind: bool = False) -> np.ndarray:
        """A noisy scripted demonstration step; ``blind`` hides the history-only information from it."""
        action = np.zeros(7, dtype=np.float32)
        if self.frozen():  # no-op phase: the same (zero) action whatever the hidden answer
            return action
        target = self._expert_target(blind)
        if target is None:  # wait (holding still up to the noise)
            action[:2] = self.expert_rng.normal(0.0, self.expert_noise / 2, 2)
            return action
        offset = (target - self.agent) / STEP_SIZE
        if not self.touch_by_contact and np.linalg.norm(offset) < 0.5:
            action[6] = 1.0  # on the target: press
            return action
        # Straight towards the target at full speed (largest component 1), plus noise.
        direction = offset / max(1.0, float(np.abs(offset).max()))
        action[:2] = np.clip(direction + self.expert_rng.normal(0.0, self.expert_noise, 2), -1.0, 1.0)
        return action

    # Task-specific ------------------------------------------------------------------------------------

    chance: float
    instruction: str

    def _setup(self) -> None:
        raise NotImplementedError

    def _force_answer(self, answer: int) -> None:
        raise ValueError(f"{type(self).__name__} has no answer to fix in reset(options=...).")

    def _draw_objects(self, draw) -> None:
        raise NotImplementedError

    def _touch(self) -> bool:
        """Handle a touch at the agent's position; return True when the episode ends."""
        raise NotImplementedError

    def _expert_target(self, blind: bool) -> np.ndarray | None:
        raise NotImplementedError


class ChoiceTask(MemoryTask):
    """After the cue and the delay, touch the one of ``self.options`` (positions) that the cue showed
    (index ``self.answer``); touching another ends the episode as a failure."""

    options: np.ndarray
    answer: int
    max_steps = 32  # after the cue and the delay

    @classmethod
    def time_limit(cls, settings: SuiteSettings) -> int:
        return settings.cue_steps + settings.delay_steps + cls.max_steps

    def frozen(self) -> bool:
        return self.step_count < self.choice_start

    def _force_answer(self, answer: int) -> None:
        if not 0 <= answer < len(self.options):
            raise ValueError(f"answer must be in [0, {len(self.options)}), got {answer}.")
        self.answer = answer

    def _touch(self):
        if self.step_count < self.choice_start:
            return False  # the game has not started
        touched = self._touched(self.options)
        if touched is None:
            return False
        self.success = touched == self.answer
        return True

    def _expert_target(self, blind):
        if self.step_count < self.choice_start:
            return None
        if blind:
            if self._blind_guess is None:
                self._blind_guess = int(self.expert_rng.integers(len(self.options)))
            return self.options[self._blind_guess]
        return self.options[self.answer]


class ShellGame(ChoiceTask):
    """Three identical cups; during the cue they are lifted and the ball under one of them shows."""

    instruction = "touch the cup that hides the ball"
    chance = 1 / 3
    cup_radius = 0.22  # wide cups, close together: a trajectory that commits to a cup hardly misses them all
    touch_radius = cup_radius

    def _setup(self):
        self.options = np.array([[-0.6, 0.35], [0.0, 0.35], [0.6, 0.35]])  # the cups
        self.answer = int(self.np_random.integers(len(self.options)))  # the cup over the ball

    def _draw_objects(self, draw):
        lifted = self.step_count < self.cue_steps
        for i, cup in enumerate(self.options):
            if lifted:
                self._disc(
                    draw, cup, 2 * self.cup_radius, outline=(120, 70, 30), width=max(1, self.image_size // 32)
                )
                if i == self.answer:
                    self._disc(draw, cup, self.cup_radius, fill=COLORS["red"])
            else:
                self._disc(draw, cup, 2 * self.cup_radius, fill=(120, 70, 30))


class RememberColor(ChoiceTask):
    """A cube is shown in the middle, then the table is empty, then N cubes appear."""

    instruction = "touch the cube that has the color you were shown"

    def __init__(self, num_cubes: int = 3, **kwargs):
        if not 2 <= num_cubes <= len(COLORS):
            raise ValueError(f"num_cubes must be in [2, {len(COLORS)}], got {num_cubes}.")
        super().__init__(**kwargs)
        self.num_cubes = num_cubes
        self.chance = 1 / num_cubes

    def _setup(self):
        names = list(COLORS)
        self.colors = [names[i] for i in self.np_random.choice(len(names), self.num_cubes, replace=False)]
        self.answer = int(self.np_random.integers(self.num_cubes))
        # On an arc of radius 1 around the agent: every cube is reached in a straight line.
        angles = np.radians(np.linspace(150.0, 30.0, self.num_cubes))
        self.options = AGENT_START + np.stack([np.cos(angles), np.sin(angles)], axis=1)  # the cubes

    def _draw_objects(self, draw):
        if self.step_count < self.cue_steps:
            self._square(draw, (0.0, 0.3), 0.16, COLORS[self.colors[self.answer]])
        elif self.step_count >= self.choice_start:
            for cube, color in zip(self.options, self.colors, strict=True):
                self._square(draw, cube, 0.12, COLORS[color])


class PushButtons(MemoryTask):
    """N buttons to press in the instructed order, going back home after every press."""

    touch_by_contact = False  # the agent passes over buttons; closing the gripper presses

    def __init__(self, num_buttons: int = 3, **kwargs):
        if not 2 <= num_buttons <= len(COLORS):
            raise ValueError(f"num_buttons must be in [2, {len(COLORS)}], got {num_buttons}.")
        super().__init__(**kwargs)
        self.num_buttons = num_buttons
        # Without history the expert does not know how many buttons it already pressed.
        self.chance = (1 / num_buttons) ** num_buttons

    @property
    def choice_start(self) -> int:
        return 0  # the order is in the instruction; what must be remembered is the progress

    def frozen(self) -> bool:
        return self.step_count < self.hold_until

    def _setup(self):
        names = list(COLORS)
        self.colors = [names[i] for i in self.np_random.choice(len(names), self.num_buttons, replace=False)]
        slots = self.np_random.choice(len(GRID), size=self.num_buttons, replace=False)
        self.buttons = GRID[slots] + self.np_random.uniform(-0.05, 0.05, size=(self.num_buttons, 2))
        self.order = [int(i) for i in self.np_random.permutation(self.num_buttons)]
        self.pressed = 0
        self.hold_until = 0  # first step after the no-op phase that follows a press
        ordered = [self.colors[i] for i in self.order]
        self.instruction = f"press the {', '.join(ordered[:-1])} and {ordered[-1]} buttons in this order"

    def _draw_objects(self, draw):
        for button, color in zip(self.buttons, self.colors, strict=True):
            self._disc(draw, button, 0.2, fill=COLORS[color], outline=(60, 60, 60), width=1)

    def _touch(self):
        button = self._touched(self.buttons)
        if button is None:
            return False
        if button != self.order[self.pressed]:
            return True  # wrong button: failure
        self.pressed += 1
        self.success = self.pressed == self.num_buttons
        # Back home, open, held there: from then on the scene is the one at the start of the episode.
        self.agent, self.gripper = AGENT_START.copy(), 0.0
        self.hold_until = self.step_count + 1 + self.hold_steps
        self._blind_guess = None
        return self.success

    def _expert_target(self, blind):
        if blind:
            if self._blind_guess is None:
                self._blind_guess = int(self.expert_rng.integers(self.num_buttons))  # guess the progress
            return self.buttons[self.order[self._blind_guess]]
        return self.buttons[self.order[self.pressed]]


TASKS: dict[str, tuple[type[MemoryTask], dict]] = {
    "ShellGame": (ShellGame, {}),
    "PushButtons": (PushButtons, {}),
    "RememberColor-3": (RememberColor, {"num_cubes": 3}),
    "RememberColor-5": (RememberColor, {"num_cubes": 5}),
    "RememberColor-9": (RememberColor, {"num_cubes": 9}),
}
