"""Names of every file, group, array and table in a scene store: the one place they live.

The tree, with shapes, dtypes, units and frames, is drawn in data/README.md.
"""

from __future__ import annotations

FORMAT_NAME = "sidp-scene-store"
# MAJOR.MINOR. A reader refuses a newer MAJOR and reads any MINOR of its own MAJOR
# (a newer minor only adds fields, which older readers ignore). See data/README.md.
FORMAT_VERSION = "1.0"

STORE_JSON = "store.json"
SCENES_TABLE = "scenes.parquet"
STARTS_TABLE = "starts.parquet"
SCENES_DIR = "scenes"
LOCK_FILE = ".lock"

# Arrays of one scene group, relative to scenes/<scene_id>/.
START_RGB_MEMORY = "starts/rgb_memory"  # (S, 8, H, W, 3) uint8, oldest first, one chunk per start
START_MEMORY_FRAME = "starts/memory_frame_index"  # (S, 8) int32 episode frame of each memory image
START_DEPTH_M = "starts/depth_m"  # (S, H, W) float32 metres, 0 = invalid
START_K = "starts/K"  # (S, 3, 3) float32 pixels, of the stored (letterboxed) image
START_T_WORLD_CAMERA = "starts/T_world_camera"  # (S, 4, 4) float64, OpenCV camera axes
START_T_BASE_CAMERA = "starts/T_base_camera"  # (S, 4, 4) float64, OpenCV camera axes
START_BASE_POSE = "starts/base_pose_world"  # (S, 3) float64 [x_m, y_m, yaw_rad]
START_EXPERT_PATH = "starts/expert_path_base"  # (S, 24, 3) float32 [x_m, y_m, yaw_rad] in the start's base frame
START_EXPERT_VALID = "starts/expert_path_valid"  # (S, 24) bool, False past the episode's end

START_ARRAYS = (
    START_RGB_MEMORY, START_MEMORY_FRAME, START_DEPTH_M, START_K, START_T_WORLD_CAMERA, START_T_BASE_CAMERA,
    START_BASE_POSE, START_EXPERT_PATH, START_EXPERT_VALID,
)

# NavDP's input and label geometry.
MEMORY_FRAMES = 8
MEMORY_STRIDE = 4
FUTURE_WAYPOINTS = 24
FUTURE_STRIDE = 4
IMAGE_SIDE = 224  # NavDP letterboxes every image to 224 x 224
