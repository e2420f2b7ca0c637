"""Smoke tasks: one small task per expert skill, proving the object library and the primitives.

Not a benchmark suite (``list_suites()`` does not list it), but reachable through the same API:
``make_env("smoke", "pick_place_bowl")``.
"""

from __future__ import annotations

from tclewm_rl.envs import experts
from tclewm_rl.envs.objects import COLORS, Basket, Block, Bowl, Button, Cylinder, Drawer, Plate
from tclewm_rl.envs.predicates import Closed, In, InRegion, Open, Pressed, Stacked
from tclewm_rl.envs.tasks.base import Place, RegionLayout, TaskSpec

TASKS: list[TaskSpec] = [
    TaskSpec(
        suite="smoke",
        name="pick_place_bowl",
        language="put the red block in the bowl",
        objects=(Block("red_block", rgba=COLORS["red"]), Bowl("bowl", rgba=COLORS["white"])),
        layout=RegionLayout(
            {
                "red_block": Place(x=(0.40, 0.62), y=(-0.25, 0.0), yaw=(-0.8, 0.8)),
                "bowl": Place(x=(0.42, 0.66), y=(0.05, 0.25)),
            }
        ),
        success=In("red_block", "bowl"),
        target="red_block",
        max_steps=200,
        expert=lambda task, rng: experts.pick_and_place(task, "red_block", "bowl", rng),
    ),
]

_DRAWER_PLACE = Place(x=(0.60, 0.64), y=(-0.05, 0.05), yaw=(-0.15, 0.15))

TASKS += [
    TaskSpec(
        suite="smoke",
        name="open_drawer",
        language="open the drawer",
        objects=(Drawer("drawer", rgba=COLORS["brown"]),),
        layout=RegionLayout({"drawer": _DRAWER_PLACE}),
        success=Open("drawer_slide", 0.6),
        target="drawer",
        max_steps=260,
        grasp_targets=(),  # no lift stage
        expert=lambda task, rng: experts.Plan(experts.open_drawer(task, "drawer", rng)),
    ),
    TaskSpec(
        suite="smoke",
        name="close_drawer",
        language="close the drawer",
        objects=(Drawer("drawer", rgba=COLORS["brown"]),),
        layout=RegionLayout({"drawer": _DRAWER_PLACE}),
        success=Closed("drawer_slide", 0.1),
        target="drawer",
        max_steps=260,
        joint_init={"drawer_slide": (0.7, 1.0)},
        grasp_targets=(),  # no lift stage
        expert=lambda task, rng: experts.Plan(experts.close_drawer(task, "drawer", rng)),
    ),
    TaskSpec(
        suite="smoke",
        name="press_button",
        language="press the button",
        objects=(Button("button", rgba=COLORS["gray"]),),
        layout=RegionLayout({"button": Place(x=(0.42, 0.62), y=(-0.2, 0.2))}),
        success=Pressed("button_press"),
        target="button",
        max_steps=200,
        grasp_targets=(),  # no lift stage
        expert=lambda task, rng: experts.Plan(experts.press_button(task, "button", rng)),
    ),
    TaskSpec(
        suite="smoke",
        name="stack_blocks",
        language="stack the red block on the blue block",
        objects=(Block("red_block", rgba=COLORS["red"]), Block("blue_block", rgba=COLORS["blue"])),
        layout=RegionLayout(
            {
                "red_block": Place(x=(0.40, 0.62), y=(-0.25, 0.0), yaw=(-0.8, 0.8)),
                "blue_block": Place(x=(0.42, 0.66), y=(0.05, 0.25), yaw=(-0.8, 0.8)),
            }
        ),
        success=Stacked("red_block", "blue_block"),
        target="red_block",
        max_steps=220,
        expert=lambda task, rng: experts.stack(task, "red_block", "blue_block", rng),
    ),
    TaskSpec(
        suite="smoke",
        name="push_block",
        language="push the yellow block to the green zone",
        objects=(Block("yellow_block", rgba=COLORS["yellow"], size=(0.025, 0.025, 0.02)),),
        layout=RegionLayout({"yellow_block": Place(x=(0.42, 0.50), y=(-0.15, 0.15), yaw=(-0.3, 0.3))}),
        success=InRegion("yellow_block", (0.56, -0.25), (0.66, 0.25)),
        target="yellow_block",
        max_steps=220,
        grasp_targets=(),  # no lift stage
        expert=lambda task, rng: experts.Plan(experts.push_to(task, "yellow_block", (0.62, 0.0), rng)),
    ),
    TaskSpec(
        suite="smoke",
        name="pick_can_place_basket",
        language="put the can in the basket",
        objects=(
            Cylinder("can", rgba=COLORS["orange"]),
            Basket("basket", rgba=COLORS["brown"]),
            Plate("plate", rgba=COLORS["white"]),
        ),  # fmt: skip
        layout=RegionLayout(
            {
                "can": Place(x=(0.40, 0.60), y=(-0.25, -0.05)),
                "basket": Place(x=(0.45, 0.62), y=(0.08, 0.22)),
                "plate": Place(x=(0.60, 0.70), y=(-0.25, -0.05)),
            }
        ),
        success=In("can", "basket"),
        target="can",
        max_steps=220,
        expert=lambda task, rng: experts.pick_and_place(task, "can", "basket", rng),
    ),
]
