"""The scan-pose head refit (head_refit.py): the fit learns a pose that the tokens determine."""

import jax
import jax.numpy as jnp
import numpy as np

from drs_vpt_jax import geometry as geo
from drs_vpt_jax import head_refit, losses
from drs_vpt_jax.models.heads.pose import PoseHead


def _cache(rng, n, tokens=8, dim=6):
  """Tokens whose mean over the valid ones sets the pose: a yaw and a translation."""
  points = rng.normal(size=(n, tokens, dim)).astype(np.float32)
  valid = rng.random((n, tokens)) < 0.8
  valid[:, 0] = True
  mean = (points * valid[..., None]).sum(1) / valid.sum(1, keepdims=True)
  yaw = 0.3 * mean[:, 0]
  quat = np.stack([0 * yaw, np.sin(yaw / 2), 0 * yaw, np.cos(yaw / 2)], -1)
  z = rng.uniform(5, 20, n).astype(np.float32)
  t = mean[:, 1:4] * z[:, None] * 0.1
  return {"points": points, "valid": valid, "quat_gt": quat.astype(np.float32),
          "t_gt": t.astype(np.float32), "z": z, "z_pred": z * 1.1}


def test_fit_learns_the_pose_the_tokens_set():
  rng = np.random.default_rng(0)
  data, held = _cache(rng, 512), _cache(rng, 64)
  head = PoseHead(16)
  params = head.init(jax.random.key(0), data["points"][:2], data["valid"][:2])["params"]
  config = head_refit.HeadRefitConfig(examples=512, steps=600, batch=32, lr=3e-3)
  fitted, stats = head_refit.fit(head, params, data, config, losses.LossConfig())
  assert stats["loss_last"] < 0.3 * stats["loss_first"], stats
  assert jax.tree.map(jnp.shape, fitted) == jax.tree.map(jnp.shape, params)

  def errors(p):
    """Held-out rotation [deg] and translation [m] (t~ / z_pred is trained to t / z)."""
    quat, t_tilde = head.apply({"params": p}, held["points"], held["valid"])
    pose = lambda q, t: geo.make_pose(geo.quat_to_matrix(jnp.asarray(q)), jnp.asarray(t))
    metric = t_tilde * (held["z"] / held["z_pred"])[:, None]
    rot, trans = geo.pose_error(pose(quat, metric), pose(held["quat_gt"], held["t_gt"]))
    return np.median(np.rad2deg(rot)), np.median(trans)

  (rot_0, trans_0), (rot_1, trans_1) = errors(params), errors(fitted)
  # Measured: 117 -> 0.5 deg, 0.79 -> 0.33 m (translation is the smaller term of the loss).
  assert rot_1 < 0.1 * rot_0 and trans_1 < 0.6 * trans_0, (rot_0, trans_0, rot_1, trans_1)
