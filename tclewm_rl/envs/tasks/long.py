"""The ``long`` suite (LIBERO-10-shaped): ten two-stage tasks that chain ``goal``-suite goals.

Success is the conjunction of both stages' predicates at the same time (LIBERO-10's ``&``); the
experts are the two stages' plans run back to back with one shared demonstrator
:class:`~tclewm_rl.envs.experts.Style`. The tasks share the ``goal`` scene
(:data:`tclewm_rl.envs.tasks.goal.SCENE_OBJECTS`, the drawer included and always starting closed),
so stage skills transfer between the suites. ``grasped`` counts any object that one of the task's
stages lifts (the paper's "a target object lifted >= 3 cm"): both blocks of
``put_red_block_in_bowl_and_blue_block_on_plate``, only the bowl of
``push_can_onto_mat_and_put_bowl_on_plate`` (a pushed can is not lifted).
"""

from __future__ import annotations

from tclewm_rl.envs.experts import Plan, Style
from tclewm_rl.envs.predicates import In, On, Pressed, Stacked
from tclewm_rl.envs.tasks.base import TaskSpec
from tclewm_rl.envs.tasks.goal import (
    SCENE_LAYOUT,
    SCENE_OBJECTS,
    OnMat,
    move_bowl_onto,
    pick_place,
    press,
    push_onto_mat,
)

SUITE = "long"


def _chain(*stages):
    """Expert factory running ``stages`` (each ``stage(task, rng, style) -> primitives``) in order."""

    def expert(task, rng):
        style = Style.sample(rng)
        return Plan([p for stage in stages for p in stage(task, rng, style)])

    return expert


def _stage(plan, lifts: tuple[str, ...] = ()):
    """A stage ``(task, rng, style) -> primitives`` carrying the objects it lifts (``.lifts``)."""
    plan.lifts = lifts
    return plan


def place(obj, dest):
    return _stage(lambda task, rng, style: pick_place(task, obj, dest, rng, style), lifts=(obj,))


def push(obj, mat):
    return _stage(lambda task, rng, style: push_onto_mat(task, obj, mat, rng, style))


def push_button(button):
    return _stage(lambda task, rng, style: press(task, button, rng, style))


def bowl_onto(bowl, dest):
    return _stage(lambda task, rng, style: move_bowl_onto(task, bowl, dest, rng, style), lifts=(bowl,))


def _task(name, language, success, target, max_steps, *stages) -> TaskSpec:
    lifted = tuple(dict.fromkeys(o for stage in stages for o in stage.lifts))  # every stage's, in order
    return TaskSpec(suite=SUITE, name=name, language=language, objects=SCENE_OBJECTS, layout=SCENE_LAYOUT,
                    success=success, target=target, max_steps=max_steps, expert=_chain(*stages),
                    grasp_targets=lifted)  # fmt: skip


TASKS: list[TaskSpec] = [
    _task("put_red_block_in_bowl_and_blue_block_on_plate",
          "put the red block in the bowl and the blue block on the plate",
          In("red_block", "bowl") & On("blue_block", "plate"), "red_block", 430,
          place("red_block", "bowl"), place("blue_block", "plate")),
    _task("press_button_and_put_red_block_in_bowl",
          "press the button and put the red block in the bowl",
          Pressed("button_press") & In("red_block", "bowl"), "red_block", 380,
          push_button("button"), place("red_block", "bowl")),
    _task("stack_red_block_on_blue_block_and_put_can_on_plate",
          "stack the red block on the blue block and put the yellow can on the plate",
          Stacked("red_block", "blue_block") & On("yellow_can", "plate"), "red_block", 420,
          place("red_block", "blue_block"), place("yellow_can", "plate")),
    _task("push_can_onto_mat_and_put_red_block_in_bowl",
          "push the yellow can onto the green mat and put the red block in the bowl",
          OnMat("yellow_can", "goal_mat") & In("red_block", "bowl"), "red_block", 420,
          push("yellow_can", "goal_mat"), place("red_block", "bowl")),
    _task("put_bowl_on_plate_and_red_block_in_bowl",
          "put the bowl on the plate and put the red block in the bowl",
          On("bowl", "plate") & In("red_block", "bowl"), "bowl", 460,
          bowl_onto("bowl", "plate"), place("red_block", "bowl")),
    _task("stack_blue_block_on_red_block_and_push_can_onto_mat",
          "stack the blue block on the red block and push the yellow can onto the green mat",
          Stacked("blue_block", "red_block") & OnMat("yellow_can", "goal_mat"), "blue_block", 400,
          place("blue_block", "red_block"), push("yellow_can", "goal_mat")),
    _task("put_blue_block_on_plate_and_stack_red_block_on_it",
          "put the blue block on the plate and stack the red block on it",
          On("blue_block", "plate") & Stacked("red_block", "blue_block"), "blue_block", 410,
          place("blue_block", "plate"), place("red_block", "blue_block")),
    _task("put_blue_block_on_plate_and_press_button",
          "put the blue block on the plate and press the button",
          On("blue_block", "plate") & Pressed("button_press"), "blue_block", 400,
          place("blue_block", "plate"), push_button("button")),
    _task("push_can_onto_mat_and_put_bowl_on_plate",
          "push the yellow can onto the green mat and put the bowl on the plate",
          OnMat("yellow_can", "goal_mat") & On("bowl", "plate"), "bowl", 420,
          push("yellow_can", "goal_mat"), bowl_onto("bowl", "plate")),
    _task("put_yellow_can_in_bowl_and_red_block_on_plate",
          "put the yellow can in the bowl and the red block on the plate",
          In("yellow_can", "bowl") & On("red_block", "plate"), "yellow_can", 420,
          place("yellow_can", "bowl"), place("red_block", "plate")),
]  # fmt: skip
