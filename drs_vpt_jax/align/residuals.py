"""Feature-metric residuals of one pyramid level, their analytic Jacobian, and the normal equations.

For scan points P_j, a pose T = T_cam_scan and level intrinsics K:
  p'_j = T P_j,  u_j = pi(K, p'_j),  r_j = F_P,j - F_I(u_j)  in R^D,
  w_j  = w_P,j * w_I(u_j) * valid_j                          (confidence weight),
and for a left update T <- exp(xi) T in the camera frame, xi = (v, omega):
  dr_j/dxi = -dF_I/du (u_j) . du/dp' (p'_j) . [I | -[p'_j]_x]      (D x 6).
The full Jacobian is never built in the solver: with G_j = dF_I/du (D x 2) and
A_j = du/dxi (2 x 6), J_j^T J_j = A_j^T (G_j^T G_j) A_j and J_j^T r_j = -A_j^T G_j^T r_j, so the
per-point work is O(D) instead of O(36 D) (`normal_equations`).

A point is valid when it projects in front of the camera inside the map minus a border, has
positive weight, and every quantity it contributes is finite; invalid points contribute zeros
(never NaN), so padded or corrupt points can stay in static-shape arrays.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from drs_vpt_jax import geometry as geo
from drs_vpt_jax.align.robust import RobustKernel

Array = jax.Array
HIGHEST = jax.lax.Precision.HIGHEST


class Linearization(NamedTuple):
  """One level linearised at one pose (one batch element, N points, D channels)."""
  residual: Array  # [N, D]  F_P - F_I(u), zero where invalid
  feature_grad: Array  # [N, D, 2]  dF_I/du at u
  uv_jacobian: Array  # [N, 2, 6]  du/dxi
  weight: Array  # [N]  w_P * w_I(u) * valid
  valid: Array  # [N] bool


def pack_image_map(features: Array, weights: Array) -> Array:
  """Image features [H, W, D] and confidences [H, W] as one [H, W, D + 1] map (one gather)."""
  return jnp.concatenate([features, weights[..., None].astype(features.dtype)], -1)


def uv_jacobian(p_cam: Array, K: Array, min_depth: float) -> Array:
  """du/dxi [N, 2, 6] for the left update exp(xi) T: [du/dp', du/dp' (-[p']_x)]."""
  du_dp = geo.project_jacobian(p_cam, K, min_depth)  # [N, 2, 3]
  # Row a of du/dp' times -[p']_x is (p' x a)^T.
  du_domega = jnp.cross(p_cam[:, None, :], du_dp)
  return jnp.concatenate([du_dp, du_domega], -1)


def linearize(T_cam_scan: Array, points: Array, point_features: Array, point_weights: Array,
              image_map: Array, K: Array, *, border: float = 2.0,
              min_depth: float = 1e-3) -> Linearization:
  """Residuals and Jacobian factors of one level at one pose.

  T_cam_scan [4, 4]; points [N, 3] in the scan frame; point_features [N, D];
  point_weights [N]; image_map [H, W, D + 1] from `pack_image_map`; K [3, 3] of this level.
  """
  h, w = image_map.shape[:2]
  p_cam = geo.transform(T_cam_scan, points)
  uv, in_view = geo.project(p_cam, K, (h, w), border, min_depth)
  sampled, grad = geo.bilinear_sample(image_map, uv)
  residual = point_features - sampled[:, :-1]
  feature_grad = grad[:, :-1]
  weight = point_weights * sampled[:, -1]
  A = uv_jacobian(p_cam, K, min_depth)

  valid = (in_view & (weight > 0) & jnp.isfinite(weight)
           & jnp.all(jnp.isfinite(residual), -1)
           & jnp.all(jnp.isfinite(feature_grad), (-2, -1))
           & jnp.all(jnp.isfinite(A), (-2, -1)))
  zero = lambda x: jnp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0.0)
  return Linearization(zero(residual), zero(feature_grad), zero(A), zero(weight), valid)


def jacobian(lin: Linearization) -> Array:
  """The full residual Jacobian dr/dxi [N, D, 6] (reference form; the solver never builds it)."""
  return -jnp.einsum("ndi,nik->ndk", lin.feature_grad, lin.uv_jacobian, precision=HIGHEST)


class NormalEquations(NamedTuple):
  H: Array  # [6, 6]  J^T W J
  g: Array  # [6]     J^T W r
  cost: Array  # []   E = sum_j w_j rho(|r_j|^2)
  num_valid: Array  # [] int32, points with non-zero weight


def normal_equations(lin: Linearization, robust: RobustKernel) -> NormalEquations:
  """Iteratively reweighted Gauss-Newton system with W = w_conf * rho'(|r|^2)."""
  sq = jnp.sum(lin.residual**2, -1)
  rho, rho_prime = robust(sq)
  w = lin.weight * rho_prime
  G, A = lin.feature_grad, lin.uv_jacobian
  GtG = jnp.einsum("ndi,ndj->nij", G, G, precision=HIGHEST)  # [N, 2, 2]
  Gtr = jnp.einsum("ndi,nd->ni", G, lin.residual, precision=HIGHEST)  # [N, 2]
  WGtGA = jnp.einsum("nij,njk->nik", w[:, None, None] * GtG, A, precision=HIGHEST)
  H = jnp.einsum("nik,nil->kl", A, WGtGA, precision=HIGHEST)
  g = -jnp.einsum("nik,ni->k", A, w[:, None] * Gtr, precision=HIGHEST)
  cost = jnp.sum(lin.weight * rho)
  return NormalEquations(H, g, cost, jnp.sum(lin.valid).astype(jnp.int32))
