"""Head layers against torch.nn with random weights, and the heads' output conventions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drs_vpt_jax.models.heads import dpt, pose, pyramid, resample, scale, scan

torch = pytest.importorskip("torch")
F = torch.nn.functional


def _nchw(x):
  return torch.from_numpy(np.ascontiguousarray(np.asarray(x).transpose(0, 3, 1, 2)))


def _nhwc(t):
  return t.detach().numpy().transpose(0, 2, 3, 1)


@pytest.mark.parametrize("factor,c_in,c_out", [(4, 6, 5), (2, 7, 7)])
def test_patch_upsample_is_conv_transpose(factor, c_in, c_out):
  torch.manual_seed(0)
  ref = torch.nn.ConvTranspose2d(c_in, c_out, factor, stride=factor)
  x = np.random.default_rng(0).normal(size=(2, 5, 7, c_in)).astype(np.float32)
  params = {"params": {"kernel": ref.weight.detach().numpy().transpose(0, 2, 3, 1),
                       "bias": ref.bias.detach().numpy()}}
  got = resample.PatchUpsample(c_out, factor).apply(params, x)
  np.testing.assert_allclose(got, _nhwc(ref(_nchw(x))), atol=1e-5)


@pytest.mark.parametrize("hw", [(28, 37), (14, 19), (5, 7), (6, 8)])
def test_stride2_conv_pads_like_pytorch(hw):
  torch.manual_seed(0)
  ref = torch.nn.Conv2d(4, 3, 3, stride=2, padding=1)
  x = np.random.default_rng(1).normal(size=(1,) + hw + (4,)).astype(np.float32)
  params = {"params": {"kernel": ref.weight.detach().numpy().transpose(2, 3, 1, 0),
                       "bias": ref.bias.detach().numpy()}}
  got = dpt.conv(3, 3, "c", stride=2).apply(params, x)
  want = _nhwc(ref(_nchw(x)))
  assert got.shape == want.shape == (1, (hw[0] + 1) // 2, (hw[1] + 1) // 2, 3)
  np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.parametrize("size_in,size_out", [((14, 19), (28, 38)), ((224, 296), (392, 518)),
                                              ((5, 7), (1, 9)), ((1, 3), (4, 4))])
def test_bilinear_align_corners(size_in, size_out):
  # Against PyTorch in float64: its float32 kernel maps coordinates in float32 and is itself
  # 8.6e-5 off the float64 result at 224x296 -> 392x518; ours is 6e-7 off.
  x = np.random.default_rng(2).normal(size=(2,) + size_in + (3,)).astype(np.float32)
  want = _nhwc(F.interpolate(_nchw(x).double(), size=size_out, mode="bilinear",
                             align_corners=True))
  np.testing.assert_allclose(resample.resize_align_corners(jnp.asarray(x), size_out), want,
                             atol=2e-6)


def _torch_dpt(w, hooks, image_hw):
  """MapAnything V1's DPT head in torch functional form, on Flax-layout weights `w`."""
  t = lambda a: torch.from_numpy(np.array(a))

  def conv(x, p, stride=1):
    k = np.asarray(p["kernel"])  # (kh, kw, in, out)
    bias = t(p["bias"]) if "bias" in p else None
    return F.conv2d(x, t(k.transpose(3, 2, 0, 1)), bias, stride=stride, padding=k.shape[0] // 2)

  def up(x, p):
    k = np.asarray(p["kernel"])  # (in, f, f, out)
    return F.conv_transpose2d(x, t(k.transpose(0, 3, 1, 2)), t(p["bias"]), stride=k.shape[1])

  h, wd = hooks[0].shape[1:3]
  levels = []
  for i, x in enumerate(hooks):
    x = conv(_nchw(x), w[f"proj_{i}"])
    if i < 2:
      x = up(x, w[f"resample_{i}"])
    elif i == 3:
      x = conv(x, w["resample_3"], stride=2)
    levels.append(conv(x, w[f"layer_rn_{i}"]))
  rcu = lambda x, p: x + conv(F.relu(conv(F.relu(x), p["conv1"])), p["conv2"])

  def fusion(p, x, skip=None):
    if skip is not None:
      x = x + rcu(skip, p["rcu1"])
    x = rcu(x, p["rcu2"])
    x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)
    return conv(x, p["out_conv"])

  path = fusion(w["refinenet4"], levels[3])[:, :, :h, :wd]
  for n in (3, 2, 1):
    path = fusion(w[f"refinenet{n}"], path, levels[n - 1])
  return path


def test_dpt_head_against_torch_functional():
  cfg = dpt.DPTConfig(layer_dims=(4, 6, 8, 10), feature_dim=8, regressor_dim=4)
  rng = np.random.default_rng(3)
  h, w = 5, 7  # odd: exercises the crop after refinenet4
  hooks = [rng.normal(size=(2, h, w, c)).astype(np.float32) for c in (12, 9, 9, 9)]
  params = dpt.DPTFeature(cfg).init(jax.random.key(0), hooks)
  params = jax.tree.map(lambda x: x + 0.1 * rng.normal(size=x.shape).astype(np.float32), params)
  paths = dpt.DPTFeature(cfg).apply(params, hooks)
  assert paths.p1.shape == (2, 8 * h, 8 * w, 8) and paths.p4.shape == (2, h, w, 8)
  want = _nhwc(_torch_dpt(params["params"], hooks, (70, 98)))
  np.testing.assert_allclose(paths.p1, want, atol=1e-4 * np.abs(want).max())


def test_dense_adaptor_conventions():
  raw = jnp.asarray(np.random.default_rng(4).normal(size=(3, 4, 6)), jnp.float32)
  out = dpt.dense_adaptor(raw)
  np.testing.assert_allclose(jnp.linalg.norm(out.rays, axis=-1), 1.0, atol=1e-6)
  np.testing.assert_allclose(out.depth, jnp.exp(raw[..., 3]), rtol=1e-6)
  assert bool(jnp.all(out.confidence > 1.0))
  np.testing.assert_array_equal(out.mask_logit, raw[..., 5])


def test_pose_head_against_torch_and_mask():
  rng = np.random.default_rng(5)
  tokens = rng.normal(size=(2, 6, 10)).astype(np.float32)
  head = pose.PoseHead(width=12)
  params = head.init(jax.random.key(0), tokens)
  params = jax.tree.map(lambda x: x + 0.1 * rng.normal(size=x.shape).astype(np.float32), params)
  quat, t = head.apply(params, tokens)
  p = jax.tree.map(lambda a: torch.from_numpy(np.array(a)), params["params"])
  lin = lambda x, q: x @ q["kernel"] + q["bias"]
  # As upstream: 1x1 convs on the [C, h, w] map, adaptive average pooling, MLP, [t, q].
  x = lin(torch.from_numpy(tokens), p["proj"])
  for i in range(2):
    y = x
    for j in range(3):
      y = F.relu(lin(y, p[f"res_{i}_{j}"]))
    x = x + y
  y = F.relu(lin(F.relu(lin(x.mean(1), p["mlp_0"])), p["mlp_1"]))
  q_ref = lin(y, p["fc_rot"])
  np.testing.assert_allclose(t, lin(y, p["fc_t"]).numpy(), atol=1e-5)
  np.testing.assert_allclose(quat, F.normalize(q_ref, dim=-1).numpy(), atol=1e-5)
  # Masked tokens are left out of the pooling exactly.
  mask = np.array([[True] * 4 + [False] * 2] * 2)
  garbage = np.where(mask[..., None], tokens, 50.0).astype(np.float32)
  a, b = head.apply(params, garbage, mask), head.apply(params, tokens[:, :4])
  np.testing.assert_allclose(a[0], b[0], atol=1e-6)
  np.testing.assert_allclose(a[1], b[1], atol=1e-6)


def test_scale_head_is_positive():
  head = scale.ScaleHead(width=8)
  x = jnp.asarray(np.random.default_rng(6).normal(size=(3, 5)) * 100, jnp.float32)
  s = head.apply(head.init(jax.random.key(0), x), x)
  assert s.shape == (3,) and bool(jnp.all(s >= 1e-8))


def test_gated_fusion_interpolates():
  fusion = scan.GatedFusion(dim=4)
  ctx = jnp.ones((2, 3, 4))
  local = jnp.zeros((2, 3, 6))
  params = fusion.init(jax.random.key(0), ctx, local)
  # With the local projection zeroed, f_out = sigmoid(g) * ctx: strictly between 0 and ctx.
  params["params"]["local_proj"] = jax.tree.map(jnp.zeros_like, params["params"]["local_proj"])
  out = fusion.apply(params, ctx, local)
  assert bool(jnp.all((out > 0) & (out < 1)))


def test_pyramid_levels_and_weights():
  cfg = pyramid.PyramidConfig(dim=5, image_channels=(6, 4, 4), point_width=8)
  paths = [jnp.ones((1, 2 * k, 3 * k, 7)) for k in (1, 2, 4)]
  img = pyramid.ImagePyramid(cfg)
  feats, weights = img.apply(img.init(jax.random.key(0), paths), paths)
  assert [f.shape for f in feats] == [(1, 2, 3, 5), (1, 4, 6, 5), (1, 8, 12, 5)]
  assert all(bool(jnp.all((w > 0) & (w < 1))) for w in weights)
  pts = pyramid.PointPyramid(cfg)
  x = jnp.ones((1, 9, 11))
  feats, weights = pts.apply(pts.init(jax.random.key(0), x), x)
  assert [f.shape for f in feats] == [(1, 9, 5)] * 3 and weights[0].shape == (1, 9)


@pytest.mark.parametrize("grid_hw", [(8, 11), (28, 37), (1, 3)])
def test_level_pixel_maps_follow_the_dpt_upsampling(grid_hw):
  # An image-x / image-y coordinate ramp on each skip grid, upsampled 2x by the DPT's own
  # align_corners resize, must read a d + b at every cell d (bilinear keeps a ramp exact).
  from drs_vpt_jax import geometry as geo
  maps = pyramid.level_pixel_maps(grid_hw)
  for level, (a, b) in enumerate(maps):
    h, w = grid_hw[0] << level, grid_hw[1] << level
    stride = 14 / (1 << level)
    ramp_x = np.broadcast_to(stride * np.arange(w) + (stride - 1) / 2, (h, w))
    ramp_y = np.broadcast_to((stride * np.arange(h) + (stride - 1) / 2)[:, None], (h, w))
    ramps = jnp.asarray(np.stack([ramp_x, ramp_y], -1)[None], jnp.float32)
    up = np.asarray(resample.resize_align_corners(ramps, (2 * h, 2 * w)))[0]
    if min(h, w) > 1:  # a one-cell axis has no ramp to follow
      np.testing.assert_allclose(up[0, :, 0], a[0] * np.arange(2 * w) + b[0], atol=1e-4)
      np.testing.assert_allclose(up[:, 0, 1], a[1] * np.arange(2 * h) + b[1], atol=1e-4)
  # The plain-resize special case of map_intrinsics is scale_intrinsics.
  K = geo.intrinsics(300.0, 310.0, 250.0, 190.0)
  s = (0.25, 0.5)
  np.testing.assert_allclose(geo.map_intrinsics(K, (4.0, 2.0), (1.5, 0.5)),
                             geo.scale_intrinsics(K, s), atol=1e-5)
