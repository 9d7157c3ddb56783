"""Frame conventions against hand-computed cases."""

import numpy as np
import pytest

from sidp_data import frames


def test_opengl_to_opencv_hand_computed():
    # An OpenGL camera at (1, 2, 0.5) looking along world +x with up = world +z:
    # OpenGL axes: x_gl (right) = -y_world, y_gl (up) = +z_world, z_gl (backward) = -x_world.
    T_gl = np.eye(4)
    T_gl[:3, 0] = [0, -1, 0]
    T_gl[:3, 1] = [0, 0, 1]
    T_gl[:3, 2] = [-1, 0, 0]
    T_gl[:3, 3] = [1, 2, 0.5]
    T_cv = frames.opengl_to_opencv(T_gl)
    # OpenCV: x right = -y_world, y down = -z_world, z forward = +x_world.
    np.testing.assert_allclose(T_cv[:3, 0], [0, -1, 0])
    np.testing.assert_allclose(T_cv[:3, 1], [0, 0, -1])
    np.testing.assert_allclose(T_cv[:3, 2], [1, 0, 0])
    np.testing.assert_allclose(T_cv[:3, 3], [1, 2, 0.5])
    # A point 2 m in front of the camera, on its optical axis.
    p_cam_cv = np.array([0, 0, 2.0, 1])
    np.testing.assert_allclose(T_cv @ p_cam_cv, [3, 2, 0.5, 1])
    np.testing.assert_allclose(frames.opencv_to_opengl(T_cv), T_gl)
    pose = frames.base_pose_from_camera(T_cv)
    np.testing.assert_allclose(pose, [1, 2, 0.0], atol=1e-12)


def test_base_camera_and_yaw():
    T_bc = frames.T_base_camera_from(1.2, np.deg2rad(30))
    assert frames.rigid_errors(T_bc) < 1e-12
    # Optical axis: forward, 30 deg below the horizon.
    np.testing.assert_allclose(T_bc[:3, 2], [np.cos(np.pi / 6), 0, -0.5], atol=1e-12)
    np.testing.assert_allclose(T_bc[:3, 0], [0, -1, 0], atol=1e-12)
    T_wb = frames.T_world_base_from_pose(np.array([3.0, -1.0, np.pi / 2]))
    pose = frames.base_pose_from_camera(T_wb @ T_bc)
    np.testing.assert_allclose(pose, [3.0, -1.0, np.pi / 2], atol=1e-12)


def test_to_base_frame_left_is_positive_y():
    base = np.array([1.0, 1.0, np.pi / 2])  # facing world +y
    pts = np.array([[1.0, 2.0, np.pi / 2], [0.0, 1.0, np.pi]])
    local = frames.to_base_frame(pts, base)
    np.testing.assert_allclose(local[0], [1, 0, 0], atol=1e-12)  # 1 m ahead
    np.testing.assert_allclose(local[1], [0, 1, np.pi / 2], atol=1e-12)  # 1 m to the left, turned left


@pytest.mark.parametrize("bad", ["nan", "scale", "shear", "lastrow"])
def test_rigid_errors_flags_bad_poses(bad):
    T = np.eye(4)
    if bad == "nan":
        T[0, 3] = np.nan
    elif bad == "scale":
        T[:3, :3] *= 1.1
    elif bad == "shear":
        T[0, 1] = 0.2
    else:
        T[3, 0] = 1.0
    assert frames.rigid_errors(T) > frames.RIGID_TOLERANCE
