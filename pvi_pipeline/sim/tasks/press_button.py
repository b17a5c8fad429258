"""press_button: press the button that stays down, with the arm on its side of the table.

The button's side is random, so which arm must move is visible only in the images. Success: the
instructed arm (the one on the button's side) pressed the cap past 8 mm with its fingers (latched,
see `buttons.PressLatch`: a slap, a wrist or the other arm does not count), the cap is still in
and no part of either robot touches it any more.
"""

from __future__ import annotations

import mujoco
import numpy as np

from pvi_pipeline.sim.scene import tcp_site
from pvi_pipeline.sim.tasks import buttons
from pvi_pipeline.sim.tasks.base import CLOSED, PICK_QUAT, Plan, Task, TaskSpec, wp
from pvi_pipeline.sim.tasks.buttons import PRESS_TCP_ABOVE_TOP

# A TCP this far above the cap top has left the home pose (~25 cm) for the table: the expert
# hovers at 8 cm before it presses, the other arm stays home.
WENT_DOWN_M = 0.12
WENT_DOWN_Z = WENT_DOWN_M + buttons.cap_top_z()  # world height of that line (the housing is fixed)

# 4 mm deeper than the nominal press so the cap ends past the 8 mm 'pressed' depth.
PRESS_TCP_Z = PRESS_TCP_ABOVE_TOP - 0.004


class PressButton(Task):
    spec = TaskSpec(
        name="press_button",
        family="press/switch",
        instruction="press the yellow button down",
        max_steps=150,
    )
    env_buttons = ("button",)

    def edit_scene(self, spec: mujoco.MjSpec) -> None:
        buttons.add_button(spec, "button", rgba=(0.95, 0.8, 0, 1), spring_return=False)

    def bind(self, model) -> None:
        super().bind(model)
        self.press = buttons.PressLatch(self, "button")

    def sample_init(self, rng):
        side = rng.choice([-1.0, 1.0])
        x = side * rng.uniform(0.08, 0.2)
        return {"button": np.array([x, rng.uniform(0.42, 0.58)])}

    def apply_init(self, data, init) -> None:
        buttons.place_button(self.model, "button", init["button"])

    def instructed_arm(self) -> str:
        """The arm on the button's side of the table: the one that must press it."""
        return "left" if self.model.body("button").pos[0] < 0 else "right"

    def reset_episode(self) -> None:
        self.press.reset(arm=self.instructed_arm())
        self.went_down: str | None = None  # the first arm whose TCP came within WENT_DOWN_M of the cap top

    def after_step(self, data) -> None:
        self.press.update(data)
        if self.went_down is None:
            self.went_down = next(
                (a for a in ("left", "right") if data.site(tcp_site(a)).xpos[2] < WENT_DOWN_Z), None
            )

    def outcome(self) -> dict:
        """The side apart from the press: did the instructed arm go down first (a policy that
        picks the side at random fails half its rollouts however well it presses)."""
        arm = self.instructed_arm()
        return {"arm": arm, "went_down": self.went_down, "chose_instructed_arm": self.went_down == arm}

    def success(self, data) -> bool:
        return (
            self.press.pressed_at is not None
            and buttons.depth(data, "button") >= buttons.PRESSED_DEPTH
            and self.press.released(data)
        )

    def plan(self, data) -> Plan:
        return self.press_plan(data, self.instructed_arm())

    def press_plan(self, data, arm: str) -> Plan:
        """Press the cap with `arm`'s closed fingertips (tests press with the wrong arm)."""
        cap = data.body("button_cap").xpos
        top = np.array([cap[0], cap[1], buttons.cap_top_z()])
        quat = PICK_QUAT[arm]
        plan = Plan()
        plan.arm(arm).extend(
            [
                wp(45, top + [0, 0, 0.08], quat, CLOSED),
                wp(70, top + [0, 0, PRESS_TCP_Z], quat, CLOSED),
                wp(85, top + [0, 0, PRESS_TCP_Z], quat, CLOSED),
                wp(110, top + [0, 0, 0.10], quat, CLOSED),
            ]
        )
        return plan


TASK = PressButton
