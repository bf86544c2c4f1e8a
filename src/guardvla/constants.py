"""Key names and shapes defined once.

Observation (one time step), as produced by every env backend and stored in the dataset:
  IMAGE_KEYS     uint8 RGB views, each (H, W, 3): third-person and wrist
  PROPRIO        float32 (PROPRIO_DIM,) end-effector xyz and gripper opening
  INSTRUCTION    the task's language instruction
Action: float32 (ACTION_DIM,) = [dx, dy, dz, drx, dry, drz, gripper] (the paper's 7-D delta action).
"""

THIRD_PERSON = "image_third"
WRIST = "image_wrist"
IMAGE_KEYS = (THIRD_PERSON, WRIST)
PROPRIO = "proprio"
INSTRUCTION = "instruction"
ACTION = "action"
TASK_ID = "task_id"

ACTION_DIM = 7
PROPRIO_DIM = 4
ROT_SLICE = slice(3, 6)
GRIPPER_INDEX = 6
