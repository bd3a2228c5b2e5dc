"""The alternating-attention trunk against a float64 NumPy reference written from the paper and
MapAnything's description (padded point tokens are *removed* there, not masked)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erf

from conftest import traced_as_training
from drs_vpt_jax.models.trunk import Trunk, TrunkConfig

CONFIG = TrunkConfig(dim=32, depth=6, heads=4, image_dim=24, point_dim=20, taps=(1, 3))


def _ln(x, p):
  m = x.mean(-1, keepdims=True)
  v = ((x - m)**2).mean(-1, keepdims=True)
  return (x - m) / np.sqrt(v + 1e-6) * p["scale"] + p["bias"]


def _dense(x, p):
  return x @ p["kernel"] + p["bias"]


def _attention(x, p, heads):
  n, d = x.shape
  qkv = _dense(x, p["qkv"]).reshape(n, 3, heads, d // heads)
  q, k, v = (np.moveaxis(qkv[:, i], 1, 0) for i in range(3))  # [heads, n, hd]
  logits = q @ np.swapaxes(k, 1, 2) / np.sqrt(d // heads)
  w = np.exp(logits - logits.max(-1, keepdims=True))
  w /= w.sum(-1, keepdims=True)
  return _dense(np.moveaxis(w @ v, 0, 1).reshape(n, d), p["proj"])


def _block(x, p, heads):
  x = x + _attention(_ln(x, p["norm1"]), p["attn"], heads)
  h = _dense(_ln(x, p["norm2"]), p["mlp"]["fc1"])
  return x + _dense(0.5 * h * (1 + erf(h / np.sqrt(2))), p["mlp"]["fc2"])


def _block_params(p, i):
  """Block i (0-based, global if even) from the scanned segments."""
  pair, start = i // 2, 0
  for k, length in enumerate(CONFIG.segments):
    if pair < start + length:
      seg = p[f"pairs_{k}"]["global" if i % 2 == 0 else "local"]
      return jax.tree.map(lambda a: a[pair - start], seg)
    start += length
  raise IndexError(i)


def _reference(p, images, points, n_valid, log_scale):
  """One scene: images [V, h, w, Ci], points [T, Cp] of which the first n_valid are real."""
  v, h, w, _ = images.shape
  heads, n = CONFIG.heads, v * h * w
  fused = _ln(images, p["fusion_norm"])
  img = _dense(fused.reshape(n, -1), p["proj_embed"])
  img[:h * w] += np.tile([0.0, 1.0], CONFIG.dim // 2)
  se = p["scale_embed"]
  hidden = _dense(np.array([[log_scale]]), se["fc1"])
  emb = se["gate"] * _dense(0.5 * hidden * (1 + erf(hidden / np.sqrt(2))), se["fc2"])
  pts = _dense(_ln(points[:n_valid], p["point_norm"]), p["point_proj"]) + emb
  scale = _dense(p["scale_token"][None], p["proj_embed"])
  x = np.concatenate([img, pts, scale])
  hooks = [fused]
  for i in range(CONFIG.depth):
    bp = _block_params(p, i)
    if i % 2 == 0:
      x = _block(x, bp, heads)
    else:
      views = [_block(x[j * h * w:(j + 1) * h * w], bp, heads) for j in range(v)]
      x = np.concatenate(views + [_block(x[n:-1], bp, heads), x[-1:]])
      if i in CONFIG.taps:
        hooks.append(_ln(x[:n], p["norm"]).reshape(v, h, w, -1))
  final = _ln(x, p["norm"])
  hooks.append(final[:n].reshape(v, h, w, -1))
  return hooks, final[n:-1], final[-1]


@pytest.fixture(scope="module")
def setup():
  rng = np.random.default_rng(0)
  b, v, h, w, t = 2, 3, 2, 3, 9
  images = rng.normal(size=(b, v, h, w, CONFIG.image_dim)).astype(np.float32)
  points = rng.normal(size=(b, t, CONFIG.point_dim)).astype(np.float32)
  n_valid = np.array([9, 5])
  valid = np.arange(t)[None] < n_valid[:, None]
  log_scale = np.array([0.3, -1.2], np.float32)
  model = Trunk(CONFIG)
  params = jax.jit(model.init)(jax.random.key(0), images, points, valid, log_scale)
  # Random norms, biases and gate, so that no parameter is a trivial 0 or 1.
  leaves, tree = jax.tree.flatten(params)
  keys = jax.random.split(jax.random.key(1), len(leaves))
  params = jax.tree.unflatten(tree, [x + 0.2 * jax.random.normal(k, x.shape)
                                     for x, k in zip(leaves, keys)])
  return model, params, images, points, valid, n_valid, log_scale


def test_trunk_matches_numpy_reference(setup):
  model, params, images, points, valid, n_valid, log_scale = setup
  out = jax.jit(model.apply)(params, images, points, valid, log_scale)
  p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
  for i in range(images.shape[0]):
    hooks, pts, scale = _reference(p, images[i].astype(np.float64), points[i].astype(np.float64),
                                   n_valid[i], float(log_scale[i]))
    # float32 against float64 through 6 blocks: 1e-4 relative to each output's scale.
    for got, want in zip(out.image_hooks, hooks):
      np.testing.assert_allclose(got[i], want, atol=1e-4 * np.abs(want).max())
    np.testing.assert_allclose(out.points[i, :n_valid[i]], pts, atol=1e-4 * np.abs(pts).max())
    np.testing.assert_allclose(out.scale_token[i], scale, atol=1e-4 * np.abs(scale).max())
    assert np.all(np.asarray(out.points[i, n_valid[i]:]) == 0.0)


def test_padded_point_tokens_have_no_influence(setup):
  model, params, images, points, valid, _, log_scale = setup
  garbage = np.where(valid[..., None], points, 1e3).astype(np.float32)
  apply = jax.jit(model.apply)
  a = apply(params, images, points, valid, log_scale)
  b = apply(params, images, garbage, valid, log_scale)
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_scale_gate_starts_closed():
  rng = np.random.default_rng(1)
  images = rng.normal(size=(1, 1, 2, 2, CONFIG.image_dim)).astype(np.float32)
  points = rng.normal(size=(1, 4, CONFIG.point_dim)).astype(np.float32)
  valid = np.ones((1, 4), bool)
  model = Trunk(CONFIG)
  params = jax.jit(model.init)(jax.random.key(0), images, points, valid, np.zeros(1, np.float32))
  outs = [jax.jit(model.apply)(params, images, points, valid, np.full(1, s, np.float32))
          for s in (-3.0, 2.0)]
  for x, y in zip(jax.tree.leaves(outs[0]), jax.tree.leaves(outs[1])):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("kwargs", [dict(depth=5), dict(taps=(2,)), dict(taps=(5,)),
                                    dict(remat="sometimes")])
def test_bad_config_is_refused(kwargs):
  with pytest.raises(ValueError):
    TrunkConfig(**({"depth": 6, "taps": (1, 3)} | kwargs))


def test_remat_policies_give_the_same_gradient(setup):
  _, params, images, points, valid, _, log_scale = setup

  def loss(cfg):
    def f(p):
      out = Trunk(cfg).apply(p, images, points, valid, log_scale)
      return sum(jnp.sum(h**2) for h in out.image_hooks) + jnp.sum(out.points**2)
    with traced_as_training():
      return jax.jit(jax.grad(f))(params)

  ref = loss(CONFIG)
  for policy in ("full", "dots"):
    got = loss(dataclasses.replace(CONFIG, remat=policy))
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
      # Recomputation may reorder float32 sums: agreement to 1e-5 of each gradient's scale.
      np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5 * np.abs(y).max())
