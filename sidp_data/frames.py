"""Frames and poses: the conventions, written once (see data/README.md).

Glossary
--------
- World frame: z-up, metres, floor near z = 0.
- Camera frame (internal): OpenCV axes, x right, y down, z forward (the optical axis).
  InternData-N1 stores camera poses with OpenGL axes (x right, y up, z backward);
  ``T_cv_gl`` converts them once, at import.
- Base frame: on the floor under the robot, x forward, y left, z up; yaw is the
  rotation about world z, +yaw = left turn.
- ``T_a_b`` is a (4, 4) homogeneous transform mapping points in frame b to frame a:
  ``p_a = T_a_b @ p_b`` and ``T_a_c = T_a_b @ T_b_c``.
"""

from __future__ import annotations

import numpy as np

# Flipping y and z turns OpenGL camera axes into OpenCV ones (and back: it is its own inverse).
# T_world_camcv = T_world_camgl @ T_GL_CV, where T_GL_CV maps OpenCV camera points to OpenGL ones.
T_GL_CV = np.diag([1.0, -1.0, -1.0, 1.0])

# A pose is accepted as rigid when its rotation is orthonormal to this tolerance:
# float32 storage of a rotation gives errors near 1e-7; 1e-4 leaves room for
# poses written with a few decimals, and still rejects scaled or sheared ones.
RIGID_TOLERANCE = 1e-4


def opengl_to_opencv(T_world_cam_gl: np.ndarray) -> np.ndarray:
    """(..., 4, 4) camera-to-world poses with OpenGL axes -> OpenCV axes."""
    return T_world_cam_gl @ T_GL_CV


def opencv_to_opengl(T_world_cam_cv: np.ndarray) -> np.ndarray:
    """(..., 4, 4) camera-to-world poses with OpenCV axes -> OpenGL axes."""
    return T_world_cam_cv @ T_GL_CV


def rigid_errors(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> (...,) worst deviation from a rigid transform (orthonormality,
    det = +1, last row 0 0 0 1). NaN/inf give inf."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    eye = np.eye(3)
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max(axis=(-1, -2))
    det = np.abs(np.linalg.det(R) - 1.0)
    last = np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    err = np.maximum(np.maximum(ortho, det), last)
    return np.where(np.isfinite(T).all(axis=(-1, -2)), err, np.inf)


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of (..., 4, 4) rigid transforms."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def yaw_rotation(yaw_rad: np.ndarray) -> np.ndarray:
    """(...,) yaw -> (..., 3, 3) rotation about z."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def T_world_base_from_pose(pose_xy_yaw: np.ndarray) -> np.ndarray:
    """(..., 3) base poses [x_m, y_m, yaw_rad] on the floor -> (..., 4, 4) T_world_base."""
    pose = np.asarray(pose_xy_yaw, dtype=np.float64)
    T = np.zeros(pose.shape[:-1] + (4, 4))
    T[..., :3, :3] = yaw_rotation(pose[..., 2])
    T[..., 0, 3] = pose[..., 0]
    T[..., 1, 3] = pose[..., 1]
    T[..., 3, 3] = 1.0
    return T


def T_base_camera_from(height_m: np.ndarray, pitch_down_rad: np.ndarray) -> np.ndarray:
    """Camera on the robot: ``height_m`` above the floor, looking along base +x,
    tilted down by ``pitch_down_rad``. Returns (..., 4, 4) T_base_camera, OpenCV axes."""
    h = np.asarray(height_m, dtype=np.float64)
    p = np.asarray(pitch_down_rad, dtype=np.float64)
    c, s = np.cos(p), np.sin(p)
    z = np.zeros_like(c)
    # Columns are the camera axes in the base frame: x_cam = -y_base (right),
    # z_cam = forward tilted down, y_cam = z_cam x x_cam (down-ish).
    x_cam = np.stack([z, -np.ones_like(c), z], -1)
    z_cam = np.stack([c, z, -s], -1)
    y_cam = np.cross(z_cam, x_cam)
    T = np.zeros(h.shape + (4, 4))
    T[..., :3, 0] = x_cam
    T[..., :3, 1] = y_cam
    T[..., :3, 2] = z_cam
    T[..., 2, 3] = h
    T[..., 3, 3] = 1.0
    return T


def base_pose_from_camera(T_world_camera: np.ndarray) -> np.ndarray:
    """(..., 4, 4) T_world_camera (OpenCV axes) -> (..., 3) base pose [x_m, y_m, yaw_rad].

    The base sits on the floor under the camera; yaw is the heading of the optical
    axis projected on the floor. This needs no assumption about what the dataset's
    extrinsic column means, only that the camera looks forward (true for NavDP robots).
    """
    T = np.asarray(T_world_camera, dtype=np.float64)
    fwd = T[..., :3, 2]
    yaw = np.arctan2(fwd[..., 1], fwd[..., 0])
    return np.stack([T[..., 0, 3], T[..., 1, 3], yaw], -1)


def to_base_frame(points_world_xy_yaw: np.ndarray, base_pose: np.ndarray) -> np.ndarray:
    """Express (..., N, 3) world [x, y, yaw] waypoints in the base frame of (..., 3) ``base_pose``."""
    pts = np.asarray(points_world_xy_yaw, dtype=np.float64)
    base = np.asarray(base_pose, dtype=np.float64)[..., None, :]
    dx = pts[..., 0] - base[..., 0]
    dy = pts[..., 1] - base[..., 1]
    c, s = np.cos(base[..., 2]), np.sin(base[..., 2])
    x = c * dx + s * dy
    y = -s * dx + c * dy
    yaw = wrap_angle(pts[..., 2] - base[..., 2])
    return np.stack([x, y, yaw], -1)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi
