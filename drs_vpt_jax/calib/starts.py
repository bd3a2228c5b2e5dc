"""The search's start poses about the guess, and random perturbations of a pose."""

from __future__ import annotations

import numpy as np

from drs_vpt_jax.calib.config import ClassicalConfig


def _grid(spacing: float, steps: tuple[int, int, int]) -> np.ndarray:
  """Points [S, 3] i * spacing, |i_axis| <= steps, nearest the origin first (zero first)."""
  axes = [np.arange(-n, n + 1) * spacing for n in steps]
  grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
  return grid[np.argsort(np.linalg.norm(grid, axis=1), kind="stable")]


def start_rotations(spacing_deg: float, steps: tuple[int, int, int]) -> np.ndarray:
  """Rotation vectors [S, 3] (rad, camera frame) i * spacing, |i_axis| <= steps; zero first."""
  return _grid(np.deg2rad(spacing_deg), steps)


def start_poses(config: ClassicalConfig) -> np.ndarray:
  """Left perturbations [S, 4, 4] of T_init the search starts from: every start rotation with
  every start shift (camera frame), the identity first."""
  shifts = _grid(config.start_shift_m, config.start_shift_steps)
  poses = []
  for omega in start_rotations(config.start_spacing_deg, config.start_steps):
    for t in shifts:
      T = rotation(omega)
      T[:3, 3] = t
      poses.append(T)
  return np.stack(poses)


def rotation(omega: np.ndarray) -> np.ndarray:
  """4x4 pose of the rotation vector omega [3] (Rodrigues, float64)."""
  theta = np.linalg.norm(omega)
  T = np.eye(4)
  if theta > 0:
    k = np.cross(np.eye(3), omega / theta)  # [omega / theta]_x
    T[:3, :3] = np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k
  return T


def perturbation(rng: np.random.Generator, rot_deg: tuple[float, float] = (1.0, 2.0),
                 trans_m: tuple[float, float] = (0.1, 0.2)) -> np.ndarray:
  """A random left perturbation [4, 4]: angle ~ U(rot_deg) about a random axis, offset ~
  U(trans_m) along a random direction (camera frame). T_init = perturbation @ T_true."""
  axis, direction = rng.normal(size=3), rng.normal(size=3)
  D = rotation(axis / np.linalg.norm(axis) * np.deg2rad(rng.uniform(*rot_deg)))
  D[:3, 3] = direction / np.linalg.norm(direction) * rng.uniform(*trans_m)
  return D
