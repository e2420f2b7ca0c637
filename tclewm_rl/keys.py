"""TensorDict key names, defined once (see docs/design.md, "Key vocabulary").

Every stage imports these constants instead of spelling keys inline, so a rename is one edit.
"""

from __future__ import annotations

PIXELS = "pixels"
AGENTVIEW = "agentview"
WRIST = "wrist"
CAMERAS: tuple[str, ...] = (AGENTVIEW, WRIST)
PIXELS_AGENTVIEW = (PIXELS, AGENTVIEW)  # uint8 [3, H, W]
PIXELS_WRIST = (PIXELS, WRIST)  # uint8 [3, H, W]

ACTION = "action"  # float32 [7]: dpos(3), daxis-angle(3), gripper (-1 open / +1 close)
ACTION_DIM = 7

PROPRIO = "proprio"
EE_POS = (PROPRIO, "ee_pos")  # [3]
EE_QUAT = (PROPRIO, "ee_quat")  # [4]
GRIPPER_QPOS = (PROPRIO, "gripper_qpos")  # [2]
JOINT_POS = (PROPRIO, "joint_pos")  # [n_joints]
JOINT_VEL = (PROPRIO, "joint_vel")  # [n_joints]
PROPRIO_KEYS: tuple[tuple[str, str], ...] = (EE_POS, EE_QUAT, GRIPPER_QPOS, JOINT_POS, JOINT_VEL)

PRIVILEGED = "privileged"  # object poses etc.: experts and analysis only, never policy input

TASK_ID = "task_id"  # int64 []
EPISODE = "episode"  # int64 [], SliceSampler's traj_key
STEP = "step"  # int64 [], step index within the episode

DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
SUCCESS = "success"
GRASPED = "grasped"  # stage flag: a target object lifted >= 3 cm above its settled height
REWARD = "reward"
NEXT = "next"

LATENT = "latent"  # [D] z_t, projector output
PATCH_TOKENS = "patch_tokens"  # [V, P, C]
CLS_TOKENS = "cls_tokens"  # [V, C]
PRED_LATENT = "pred_latent"  # [D] predictor output for z_{t+1}
ACTION_CHUNK = "action_chunk"  # [H, 7]
ACTION_CHUNK_LEN = 8
VISUAL_TOKENS = "visual_tokens"  # [V * (1 + 4*4), C]: per view CLS + 4x4 pooled patch grid, BC input
IS_INIT = "is_init"  # bool [1], set by torchrl's InitTracker on the first step of an episode
