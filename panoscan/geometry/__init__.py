"""Geometry: rotations, the camera model and the equirectangular sphere (docs/FORMAT.md conventions)."""

from panoscan.geometry.camera import CAMERA_PRESETS, DISTORTION_MODELS, Camera
from panoscan.geometry.pano_rotate import rotate_mask, rotate_pano
from panoscan.geometry.rotations import (
    angular_velocity,
    axis_angle_quat,
    hat,
    interpolate_quats,
    matrix_to_quat,
    quat_angle,
    quat_conjugate,
    quat_identity,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_matrix,
    quat_to_rotvec,
    rotvec_to_quat,
    slerp,
    so3_exp,
    so3_log,
    vee,
)
from panoscan.geometry.sphere import (
    coverage_mask,
    dir_to_equirect,
    equirect_grid_dirs,
    equirect_to_dir,
    event_map,
    events_to_directions,
    select_rotations,
    sphere_fraction,
    view_extent,
)

__all__ = [
    "CAMERA_PRESETS", "DISTORTION_MODELS", "Camera",
    "angular_velocity", "axis_angle_quat", "hat", "interpolate_quats", "matrix_to_quat", "quat_angle",
    "quat_conjugate", "quat_identity", "quat_multiply", "quat_normalize", "quat_rotate", "quat_to_matrix",
    "quat_to_rotvec", "rotvec_to_quat", "slerp", "so3_exp", "so3_log", "vee",
    "coverage_mask", "sphere_fraction", "view_extent", "dir_to_equirect", "equirect_grid_dirs", "equirect_to_dir", "event_map",
    "events_to_directions", "select_rotations", "rotate_pano", "rotate_mask",
]
