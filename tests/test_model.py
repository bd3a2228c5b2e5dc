"""The whole DRS-VPT model (tiny preset): shapes, compilation per bucket, gradients."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import traced_as_training
from drs_vpt_jax.align.loss import ReprojectionLossConfig, reprojection_loss
from drs_vpt_jax.models import drs_vpt
from drs_vpt_jax.models.ptv3_host.prepare import build_scan, common_caps, pad_scan
from drs_vpt_jax.models.ptv3_host.structure import stack_padded
from drs_vpt_jax.optim import param_path

TINY = drs_vpt.preset("tiny")
# (H, W) of three of MapAnything's aspect ratios at long side 518 (landscape, portrait, wide).
ASPECTS = [(392, 518), (518, 392), (168, 518)]


def _batch(sizes, seed=0):
  """Clouds of the given sizes in [-1, 1]^3 (scan frame), padded to one bucket."""
  rng = np.random.default_rng(seed)
  points = [rng.uniform(-1.0, 1.0, (n, 3)) for n in sizes]
  normals = [np.tile([0.0, 0.0, 1.0], (n, 1)) for n in sizes]
  scans = [build_scan(p, grid_size=0.05, normals=nrm, seed=seed) for p, nrm in zip(points, normals)]
  caps = common_caps(scans)
  return jax.tree.map(jnp.asarray, stack_padded(
      [pad_scan(s, caps, TINY.num_point_tokens) for s in scans]))


@pytest.fixture(scope="module")
def params():
  return drs_vpt.init_params(TINY, jax.random.key(0))


# Each view count and each aspect once: the shapes depend on them separably, and each pair
# traces the whole model (about 6 s on 2 cores).
@pytest.mark.parametrize("views, hw", list(zip([1, 2, 4], ASPECTS)))
def test_output_shapes_and_dtypes(params, views, hw):
  scan = _batch([900, 600])
  h, w = hw
  images, K, _ = drs_vpt.example_inputs(TINY, batch=2, views=views, image_hw=(h, w))
  out = jax.eval_shape(lambda p: drs_vpt.DRSVPT(TINY).apply(p, images, K, scan), params)
  n0 = scan["valid_0"].shape[1]
  v = out.views
  assert v.quat.shape == (2, views, 4) and v.t_tilde.shape == (2, views, 3)
  assert v.rays.shape == v.local_points.shape == v.world_points.shape == (2, views, h, w, 3)
  assert v.depth.shape == v.confidence.shape == v.mask_logit.shape == (2, views, h, w)
  assert out.scale.shape == (2,)
  assert out.scan.points_tilde.shape == (2, n0, 3) and out.scan.confidence.shape == (2, n0)
  assert out.scan.quat.shape == (2, 4) and out.scan.t_tilde.shape == (2, 3)
  gh, gw = h // 14, w // 14
  for level, factor in enumerate((2, 4, 8)):
    assert out.pyramids.image_features[level].shape == (2, factor * gh, factor * gw, 24)
    assert out.pyramids.image_weights[level].shape == (2, factor * gh, factor * gw)
    assert out.pyramids.point_features[level].shape == (2, n0, 24)
  assert out.alignment.T_levels.shape == (3, 2, 4, 4)
  floats = [x for x in jax.tree.leaves(out) if jnp.issubdtype(x.dtype, jnp.floating)]
  assert all(x.dtype == jnp.float32 for x in floats)


def test_jit_same_bucket_does_not_recompile(params):
  images, K, _ = drs_vpt.example_inputs(TINY, batch=1, views=2, image_hw=(42, 56))
  apply = jax.jit(drs_vpt.DRSVPT(TINY).apply)
  a, b = _batch([900], seed=0), _batch([750], seed=5)  # both in the same caps
  assert jax.tree.map(jnp.shape, a) == jax.tree.map(jnp.shape, b)
  out_a = apply(params, images, K, a)
  out_b = apply(params, images, K, b)
  assert apply._cache_size() == 1
  assert int(a["size_0"][0]) != int(b["size_0"][0])
  for out in (out_a, out_b):
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(out)
               if jnp.issubdtype(x.dtype, jnp.floating))
  # Padded voxels carry nothing.
  pad = ~b["valid_0"][0]
  assert float(jnp.abs(out_b.pyramids.point_weights[-1][0][pad]).max()) == 0.0


def _visible(params):
  """Params whose scan pose puts the cloud 4 m in front of camera 0 with s = 1, and whose
  zero-initialised gates are opened (as after a first update), so every param is reachable."""
  p = jax.tree.map(lambda x: x, params)
  head = p["params"]["scan_pose_head"]["fc_t"]
  head["kernel"] = jnp.zeros_like(head["kernel"])
  head["bias"] = jnp.asarray([0.0, 0.0, 4.0])
  p["params"]["scale_head"]["output_proj"]["bias"] = jnp.zeros((1,))
  p["params"]["trunk"]["scale_embed"]["gate"] = jnp.full_like(
      p["params"]["trunk"]["scale_embed"]["gate"], 0.1)
  return p


def _proxy_total_loss(params, images, K, scan, T_gt):
  """Every output of the model enters: a sum of simple terms plus the reprojection loss."""
  out = drs_vpt.DRSVPT(TINY).apply(params, images, K, scan)
  v, s = out.views, out.scan
  terms = [jnp.mean(v.world_points**2), jnp.mean(jnp.log(v.confidence)), jnp.mean(v.mask_logit),
           jnp.mean(v.quat * jnp.arange(4.0)), jnp.mean(v.t_tilde), jnp.mean(out.scale),
           jnp.mean(jnp.where(s.valid[..., None], s.points_tilde, 0.0)),
           jnp.mean(jnp.where(s.valid, jnp.log(s.confidence), 0.0)),
           jnp.mean(s.quat * jnp.arange(4.0))]
  strides = tuple(images.shape[2] / f.shape[1] for f in out.pyramids.image_features)
  reproj, _ = reprojection_loss(T_gt, out.alignment.T_levels, out.T_init, scan["coord_0"],
                                scan["valid_0"], K[:, 0], images.shape[2:4], strides,
                                ReprojectionLossConfig(gate=False, clamp=1e6))
  return sum(terms) + jnp.mean(reproj)


def test_every_trainable_param_gets_a_gradient(params):
  images, K, _ = drs_vpt.example_inputs(TINY, batch=1, views=2, image_hw=(42, 56))
  scan = _batch([900], seed=3)
  T_gt = jnp.eye(4).at[:3, 3].set(jnp.asarray([0.05, -0.05, 4.1]))[None]
  with traced_as_training():
    grads = jax.jit(jax.grad(_proxy_total_loss))(_visible(params), images, K, scan, T_gt)
  flat = jax.tree_util.tree_flatten_with_path(grads["params"])[0]
  dead = []
  for path, g in flat:  # in NumPy: an eager jnp reduction per leaf shape is a compile each
    name, g = param_path(path), np.asarray(g)
    assert np.all(np.isfinite(g)), name
    if name.startswith("encoder/"):
      assert np.abs(g).max() == 0.0, f"frozen {name} got a gradient"
    elif np.abs(g).max() == 0.0:
      dead.append(name)
  assert not dead, f"no gradient reaches {dead}"


def test_refinement_starts_where_asked(params):
  """T_start replaces the head's pose as the refinement's start where use_start is set."""
  images, K, _ = drs_vpt.example_inputs(TINY, batch=1, views=1, image_hw=(42, 56))
  scan = _batch([900], seed=2)
  T_start = jnp.eye(4).at[:3, 3].set(jnp.asarray([0.1, 0.0, 4.0]))[None]
  apply = jax.jit(lambda use: drs_vpt.DRSVPT(TINY).apply(
      params, images, K, scan, T_start=T_start, use_start=use))
  moved, kept = apply(jnp.asarray([True])), apply(jnp.asarray([False]))
  np.testing.assert_array_equal(moved.alignment.T_start, T_start)
  np.testing.assert_array_equal(kept.alignment.T_start, kept.T_init)
  np.testing.assert_array_equal(moved.T_init, kept.T_init)  # the head's pose is untouched


def test_detach_start_stops_the_refinements_gradient_at_the_heads_pose():
  """With detach, the refinement's start carries no gradient to the head's pose, also where
  use_start keeps the head's pose (the train step's mix of starts); without it, it does. The
  model takes its start from this function (DRSVPT.__call__)."""
  T_init = jnp.eye(4)[None].repeat(2, 0).at[:, :3, 3].set(1.0)
  T_start = jnp.eye(4)[None].repeat(2, 0)
  use = jnp.asarray([True, False])
  for T_s, u in ((None, None), (T_start, use)):
    grad = lambda detach: jax.grad(lambda T: jnp.sum(
        drs_vpt.refinement_start(T, T_s, u, detach) ** 2))(T_init)
    assert float(jnp.abs(grad(True)).max()) == 0.0
    g = grad(False)
    assert float(jnp.abs(g[1]).max()) > 0.0  # the element that keeps the head's pose
    if u is not None:
      assert float(jnp.abs(g[0]).max()) == 0.0  # the element started at T_start


@pytest.mark.parametrize("tokens", ["input", "sonata+input"])
def test_point_tokens_from_sonatas_inputs(tokens):
  """point_tokens="input": the scan pose head sees Sonata's inputs, not its features (changing
  Sonata's params leaves it and moves only the fused per-point outputs); "sonata+input": both,
  the inputs through the trunk's point_input_embed."""
  config = dataclasses.replace(TINY, point_tokens=tokens)
  p = drs_vpt.init_params(config, jax.random.key(1))
  assert ("point_input_embed" in p["params"]["trunk"]) == (tokens == "sonata+input")
  images, K, _ = drs_vpt.example_inputs(config, batch=1, views=1, image_hw=(42, 56))
  scan = _batch([900], seed=3)
  apply = jax.jit(lambda p: drs_vpt.DRSVPT(config).apply(p, images, K, scan, align=False))
  moved = jax.tree.map(lambda x: x, p)
  moved["params"]["sonata"] = jax.tree.map(lambda x: x * 1.5 + 0.1, p["params"]["sonata"])
  a, b = apply(p), apply(moved)
  same = np.allclose(a.scan.quat, b.scan.quat, atol=1e-6) and np.allclose(
      a.scan.t_tilde, b.scan.t_tilde, atol=1e-6)
  assert same == (tokens == "input")
  assert not np.allclose(a.scan.points_tilde, b.scan.points_tilde, atol=1e-4)
  with pytest.raises(ValueError, match="point_tokens"):
    drs_vpt.DRSVPTConfig(point_tokens="raw")
