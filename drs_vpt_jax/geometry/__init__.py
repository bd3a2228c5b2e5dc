"""Pure-jnp geometry: SE(3), quaternions, pinhole camera, bilinear sampling."""

from drs_vpt_jax.geometry.camera import (focal_center, in_image, intrinsics, map_intrinsics,
                                         pixel_grid, project, project_jacobian, rays,
                                         scale_intrinsics, unproject)
from drs_vpt_jax.geometry.quaternion import matrix_to_quat, quat_to_matrix
from drs_vpt_jax.geometry.sampling import bilinear_sample
from drs_vpt_jax.geometry.se3 import (compose, hat, inverse, make_pose, matmul, matvec, pose_error,
                                      rotation, rotation_angle, se3_exp, se3_log, so3_exp,
                                      so3_log, transform, translation, vee)
