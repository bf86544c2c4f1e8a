"""Meta-World tasks GuardVLA knows: instruction, scripted expert, and whether it can be solved from the images.

A task is image-solvable when everything the policy must know beyond the end-effector state (object and goal
positions) is visible in the two views. Tasks whose goal is a randomly placed invisible site (e.g. reach,
pick-place) are not: the goal moves per variation but cannot be seen, so a policy without privileged state
cannot succeed reliably. Tasks whose goal is fixed relative to a visible object (drawer, door, window,
button) are.
"""

from __future__ import annotations

from dataclasses import dataclass

from guardvla.plugins import check_name


@dataclass(frozen=True)
class TaskSpec:
    instruction: str
    expert: str  # class name in metaworld.policies
    image_solvable: bool
    max_steps: int = 200


TASKS: dict[str, TaskSpec] = {
    "drawer-close": TaskSpec("close the drawer", "SawyerDrawerCloseV3Policy", True, 150),
    "drawer-open": TaskSpec("open the drawer", "SawyerDrawerOpenV3Policy", True, 200),
    "button-press-topdown": TaskSpec("press the button from the top", "SawyerButtonPressTopdownV3Policy", True, 150),
    "button-press": TaskSpec("press the button", "SawyerButtonPressV3Policy", True, 150),
    "window-open": TaskSpec("slide the window open", "SawyerWindowOpenV3Policy", True, 200),
    "window-close": TaskSpec("slide the window closed", "SawyerWindowCloseV3Policy", True, 200),
    "door-open": TaskSpec("open the door", "SawyerDoorOpenV3Policy", True, 200),
    "door-close": TaskSpec("close the door", "SawyerDoorCloseV3Policy", True, 200),
    "handle-press": TaskSpec("press the handle down", "SawyerHandlePressV3Policy", True, 150),
    "faucet-open": TaskSpec("turn the faucet on", "SawyerFaucetOpenV3Policy", True, 200),
    "faucet-close": TaskSpec("turn the faucet off", "SawyerFaucetCloseV3Policy", True, 200),
    "plate-slide": TaskSpec("slide the plate into the goal", "SawyerPlateSlideV3Policy", True, 200),
    "coffee-button": TaskSpec("push the button on the coffee machine", "SawyerCoffeeButtonV3Policy", True, 150),
    "push": TaskSpec("push the puck to the goal", "SawyerPushV3Policy", False, 200),
    "reach": TaskSpec("reach the goal position", "SawyerReachV3Policy", False, 150),
    "pick-place": TaskSpec("pick up the puck and place it at the goal", "SawyerPickPlaceV3Policy", False, 200),
}


def spec(task: str) -> TaskSpec:
    check_name("Meta-World task", task, TASKS)
    return TASKS[task]


def instruction_for(task: str) -> str:
    return spec(task).instruction


def check_task(task: str) -> None:
    spec(task)


def all_instructions() -> list[str]:
    return sorted({s.instruction for s in TASKS.values()})
