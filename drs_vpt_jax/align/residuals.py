"""Feature-metric residuals of one pyramid level, their analytic Jacobian, and the normal equations.

For scan points P_j, a pose T = T_cam_scan and level intrinsics K:
  p'_j = T P_j,  u_j = pi(K, p'_j),  r_j = F_P,j - F_I(u_j)  in R^D,
  w_j  = w_P,j * w_I(u_j) * valid_j                          (confidence weight),
and for a left update T <- exp(xi) T in the camera frame, xi = (v, omega):
  dr_j/dxi = -dF_I/du (u_j) . du/dp' (p'_j) . [I | -[p'_j]_x]      (D x 6).
The full Jacobian is never built in the solver: with G_j = dF_I/du (D x 2) and
A_j = du/dxi (2 x 6), J_j^T J_j = A_j^T (G_j^T G_j) A_j and J_j^T r_j = -A_j^T G_j^T r_j, so the
per-point work is O(D) instead of O(36 D) (`normal_equations`).

With `normalize`, both features are unit vectors where they meet: F_P,j / |F_P,j| against
the bilinear sample of the raw map, normalised after sampling, s^ = s / |s|, whose derivative
is (I - s^ s^^T) ds/du / |s|. (Normalising each cell first and interpolating the unit cells
would leave a residual of 1 - |blend| between cells even at the truth: a pull of every point
towards cell centres that moves the energy's minimum; align/oracle.py measures it.)

A point counts when it projects in front of the camera inside the map minus a border, has
positive weight, and every quantity it contributes to the normal equations is finite; the
finiteness test runs on the per-point reductions (|r|^2, G^T G, G^T r), not on the D-wide rows,
which saves three passes over the data. Points that do not count contribute exact zeros, so
padded or corrupt points can stay in static-shape arrays.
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
  """One level linearised at one pose (one batch element, N points, D channels).

  Rows of points that are not `valid` are unspecified and may be non-finite;
  `normal_equations` excludes them, and points whose contributions are non-finite.
  """
  residual: Array  # [N, D]  F_P - F_I(u)
  feature_grad: Array  # [2, N, D]  dF_I/du and dF_I/dv at u
  uv_jacobian: Array  # [N, 2, 6]  du/dxi
  weight: Array  # [N]  w_P * w_I(u), zero where not valid
  valid: Array  # [N] bool: in view, positive finite weight


def uv_jacobian(p_cam: Array, K: Array, min_depth: float) -> Array:
  """du/dxi [N, 2, 6] for the left update exp(xi) T: [du/dp', du/dp' (-[p']_x)]."""
  du_dp = geo.project_jacobian(p_cam, K, min_depth)  # [N, 2, 3]
  # Row a of du/dp' times -[p']_x is (p' x a)^T.
  du_domega = jnp.cross(p_cam[:, None, :], du_dp)
  return jnp.concatenate([du_dp, du_domega], -1)


NORM_EPS = 1e-6  # |F| below this is treated as this (the fused kernel's too)


def l2_normalize(x: Array) -> Array:
  """x / max(|x|, NORM_EPS) over the last axis."""
  return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(x * x, -1, keepdims=True), NORM_EPS**2))


def normalized_sample(sampled: Array, grad: Array) -> tuple[Array, Array]:
  """(s^ [N, D], ds^/du and ds^/dv [2, N, D]) of bilinear samples s [N, D] and their
  gradient [2, N, D]: s^ = s / |s|, ds^ = (ds - s^ (s^ . ds)) / |s|."""
  inv = jax.lax.rsqrt(jnp.maximum(jnp.sum(sampled * sampled, -1, keepdims=True), NORM_EPS**2))
  unit = sampled * inv
  along = jnp.sum(unit[None] * grad, -1, keepdims=True)
  return unit, (grad - unit[None] * along) * inv[None]


def linearize(T_cam_scan: Array, points: Array, point_features: Array, point_weights: Array,
              image_features: Array, image_weights: Array, K: Array, *, border: float = 2.0,
              min_depth: float = 1e-3, normalize: bool = False) -> Linearization:
  """Residuals and Jacobian factors of one level at one pose.

  T_cam_scan [4, 4]; points [N, 3] in the scan frame; point_features [N, D];
  point_weights [N]; image_features [H, W, D]; image_weights [H, W]; K [3, 3] of this level.
  normalize: unit point features against the map's samples normalised after sampling.
  (Features and confidences are sampled separately: packing them into one [H, W, D + 1] map
  saves a gather but costs slicing copies, measured slower on CPU.)
  """
  h, w = image_features.shape[:2]
  p_cam = geo.transform(T_cam_scan, points)
  uv, in_view = geo.project(p_cam, K, (h, w), border, min_depth)
  sampled, grad = geo.bilinear_sample(image_features, uv)
  if normalize:
    point_features = l2_normalize(point_features)
    sampled, grad = normalized_sample(sampled, grad)
  weight = point_weights * geo.bilinear_sample(image_weights[..., None], uv)[0][:, 0]
  valid = in_view & (weight > 0) & jnp.isfinite(weight)
  return Linearization(point_features - sampled, grad, uv_jacobian(p_cam, K, min_depth),
                       jnp.where(valid, weight, 0.0), valid)


def jacobian(lin: Linearization) -> Array:
  """The full residual Jacobian dr/dxi [N, D, 6] (reference form; the solver never builds it)."""
  return -jnp.einsum("ind,nik->ndk", lin.feature_grad, lin.uv_jacobian, precision=HIGHEST)


class NormalEquations(NamedTuple):
  H: Array  # [6, 6]  J^T W J
  g: Array  # [6]     J^T W r
  cost: Array  # []   E = sum_j w_j rho(|r_j|^2)
  num_valid: Array  # [] int32, points that contributed


def _dot(a: Array, b: Array) -> Array:
  return jnp.einsum("nd,nd->n", a, b, precision=HIGHEST)


Reductions = tuple[Array, Array, Array, Array, Array, Array]  # |r|^2, gu.gu, gu.gv, gv.gv, gu.r, gv.r


def reductions(lin: Linearization) -> Reductions:
  """The six per-point D-reductions [N] of a linearization's residual and feature gradient."""
  gu, gv = lin.feature_grad
  r = lin.residual
  return _dot(r, r), _dot(gu, gu), _dot(gu, gv), _dot(gv, gv), _dot(gu, r), _dot(gv, r)


def normalized_reductions(lin: Linearization, point_features: Array) -> Reductions:
  """`reductions` of `linearize(..., normalize=True)` from the raw linearization (residual
  f - s, gradients a, b of s) without building the normalised rows: ten dot products of f, s,
  a, b (the fused kernel's algebra, kernels/normal_equations.cc). With inv = 1 / max(|s|, eps),
  q = |s|^2 inv^2, s^.a = (s.a) inv and f^.s^ = (f.s) inv / max(|f|, eps):
  |r|^2 = |f^|^2 - 2 f^.s^ + q, gu.gu = inv^2 (a.a - (s^.a)^2 (2 - q)),
  gu.r = inv (a.f^ - (s^.a) f^.s^ - (s^.a)(1 - q)), and likewise for v."""
  f = point_features
  s = f - lin.residual
  a, b = lin.feature_grad
  ff, fs, ss = _dot(f, f), _dot(f, s), _dot(s, s)
  inv = jax.lax.rsqrt(jnp.maximum(ss, NORM_EPS**2))
  finv = jax.lax.rsqrt(jnp.maximum(ff, NORM_EPS**2))
  q = ss * inv * inv
  sa, sb, fs_u = _dot(s, a) * inv, _dot(s, b) * inv, fs * inv * finv
  inv2, two_q = inv * inv, 2.0 - q
  return (ff * finv * finv - 2.0 * fs_u + q,
          inv2 * (_dot(a, a) - sa * sa * two_q), inv2 * (_dot(a, b) - sa * sb * two_q),
          inv2 * (_dot(b, b) - sb * sb * two_q),
          inv * (_dot(a, f) * finv - sa * fs_u - sa * (1.0 - q)),
          inv * (_dot(b, f) * finv - sb * fs_u - sb * (1.0 - q)))


def normal_equations(lin: Linearization, robust: RobustKernel,
                     dots: Reductions | None = None) -> NormalEquations:
  """Iteratively reweighted Gauss-Newton system with W = w_conf * rho'(|r|^2).

  Per point J^T J = A^T (G^T G) A and J^T r = -A^T G^T r, with G = [g_u, g_v] (D x 2) and
  A = du/dxi (2 x 6). The D-reductions are dot products over the minor axis (batched
  einsums of N tiny matrices lower to N small matmuls on CPU, measured 2-3x slower);
  `dots` gives them instead (`normalized_reductions`).
  """
  sq, guu, guv, gvv, bu, bv = reductions(lin) if dots is None else dots
  A = lin.uv_jacobian
  ok = (lin.valid & jnp.isfinite(sq + guu + gvv + guv + bu + bv)
        & jnp.isfinite(jnp.sum(A, (1, 2))))
  rho, rho_prime = robust(jnp.where(ok, sq, 0.0))
  w = jnp.where(ok, lin.weight * rho_prime, 0.0)
  zero = lambda x: jnp.where(ok, x, 0.0)
  A = jnp.where(ok[:, None, None], A, 0.0)
  Au, Av = A[:, 0], A[:, 1]
  Muu, Muv, Mvv = zero(w * guu), zero(w * guv), zero(w * gvv)
  mm = lambda a, b: jnp.einsum("nk,nl->kl", a, b, precision=HIGHEST)
  H = mm(Au, Muu[:, None] * Au + Muv[:, None] * Av) + mm(Av, Muv[:, None] * Au + Mvv[:, None] * Av)
  vec = lambda c, a: jnp.einsum("n,nk->k", c, a, precision=HIGHEST)
  g = -(vec(zero(w * bu), Au) + vec(zero(w * bv), Av))
  cost = jnp.sum(jnp.where(ok, lin.weight * rho, 0.0))
  return NormalEquations(H, g, cost, jnp.sum(ok).astype(jnp.int32))
