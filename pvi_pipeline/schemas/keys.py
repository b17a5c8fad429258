"""Keys spelled once. Every layer imports these instead of writing the strings again."""

# Camera views, in the order they are stacked everywhere (the V axis of [B, V, ...] tensors).
VIEWS: tuple[str, ...] = ("cam_high", "cam_left_wrist", "cam_right_wrist")


def view_order(views) -> list[str]:
    """The order views are stacked in everywhere (extract, eval): VIEWS first, then any others."""
    views = list(views)
    return [v for v in VIEWS if v in views] + [v for v in views if v not in VIEWS]


# LeRobot dataset feature keys (ALOHA naming, as in lerobot/aloha_* datasets).
OBS_STATE = "observation.state"
# Object poses (low-dim / privileged mode, LeRobot's key); optional in a dataset.
OBS_ENV_STATE = "observation.environment_state"
ACTION = "action"
IMAGE_PREFIX = "observation.images."


def image_key(view: str) -> str:
    return IMAGE_PREFIX + view


# Robot dimensions: 6 joints + 1 gripper per arm.
STATE_DIM = 14
ACTION_DIM = 14
# Action chunk length H predicted per sample (GR00T N1.5 action_horizon).
ACTION_HORIZON = 16

# Training-batch keys (what the cache reader yields and the models consume).
B_STATE = "state"  # [B, STATE_DIM] float32, normalized
B_ENV_STATE = "environment_state"  # [B, E] float32, normalized (only in low-dim runs)
B_ACTION = "action"  # [B, H, ACTION_DIM] float32, normalized
B_ACTION_MASK = "action_mask"  # [B, H] bool, False where the chunk ran past the episode end
B_VL_EMBS = "vl_embs"  # [B, S, D] VLM token embeddings
B_VL_MASK = "vl_mask"  # [B, S] bool, True for real tokens
B_AUX = "aux"  # dict[encoder_name, Tensor [B, N, d_E]]
B_EMBODIMENT = "embodiment_id"  # [B] long
B_TASK_INDEX = "task_index"  # [B] long
B_EPISODE_INDEX = "episode_index"  # [B] long
B_FRAME_INDEX = "frame_index"  # [B] long
