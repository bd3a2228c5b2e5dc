"""Sonata/PTv3 encoder on host structure: invariances, padding, gradients, weight import."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import traced_as_training
from drs_vpt_jax.convert import sonata as convert_sonata
from drs_vpt_jax.models import ptv3
from drs_vpt_jax.models.ptv3_host import structure as st

SMALL = ptv3.PTv3Config(channels=(8, 16, 16, 24, 24), depths=(1, 1, 1, 2, 1),
                        heads=(1, 2, 2, 3, 3), out_dim=16)
PATCH = 64


def _cloud(seed, n=700):
  rng = np.random.default_rng(seed)
  return rng.uniform(0, 4, (n, 3))


def _padded(coord, caps=(1024, 1024, 512, 256, 128), raw_cap=1024, perms=None):
  perms = st.order_permutations(0) if perms is None else perms
  s = st.build_structure(coord, 0.15, perms, sample_seed=0, patch_size=PATCH)
  return s, jax.tree.map(jnp.asarray, st.pad_structure(s, caps, raw_cap, PATCH))


def _feat(s, cap, seed=0):
  f = np.zeros((cap, SMALL.in_channels), np.float32)
  f[:len(s.sample.index)] = np.random.default_rng(seed).normal(size=(len(s.sample.index), SMALL.in_channels))
  return jnp.asarray(f)


@pytest.fixture(scope="module")
def params():
  s, padded = _padded(_cloud(0))
  return jax.jit(ptv3.Sonata(SMALL).init)(jax.random.key(0), _feat(s, 1024), padded)["params"]


def _apply(params, feat, padded):
  return jax.jit(lambda p, f, t: ptv3.Sonata(SMALL).apply({"params": p}, f, t))(params, feat, padded)


def test_forward_is_finite_and_padded_rows_stay_zero(params):
  s, padded = _padded(_cloud(1))
  out, stages = _apply(params, _feat(s, 1024), padded)
  n = len(s.sample.index)
  assert out.shape == (1024, SMALL.out_dim) and np.isfinite(np.asarray(out)).all()
  assert np.all(np.asarray(out)[n:] == 0) and np.abs(np.asarray(out)[:n]).max() > 0
  for i, f in enumerate(stages):
    assert np.all(np.asarray(f)[s.stages[i].size:] == 0)
  raw = ptv3.to_raw_points(out, padded["raw_to_voxel"])
  np.testing.assert_array_equal(np.asarray(raw)[:len(s.sample.inverse)],
                                np.asarray(out)[s.sample.inverse])


def test_permutation_equivariance_and_padding_invariance(params):
  # One point per voxel (a lattice of 0.16 m > the 0.15 m voxel: no two points share a voxel
  # wherever the centring puts the grid), so the voxel choice cannot depend on the input order.
  g = np.unique(np.random.default_rng(2).integers(0, 25, (800, 3)), axis=0)
  coord = g * 0.16
  perm = np.random.default_rng(3).permutation(len(coord))
  s1, p1 = _padded(coord)
  s2, p2 = _padded(coord[perm])
  np.testing.assert_array_equal(s1.stages[0].grid_coord, s2.stages[0].grid_coord)
  f = np.random.default_rng(4).normal(size=(len(coord), SMALL.in_channels)).astype(np.float32)
  feat = lambda s, rows, cap: jnp.asarray(np.pad(rows[s.sample.index], ((0, cap - len(s.sample.index)), (0, 0))))
  out1, _ = _apply(params, feat(s1, f, 1024), p1)
  out2, _ = _apply(params, feat(s2, f[perm], 1024), p2)
  raw1 = np.asarray(ptv3.to_raw_points(out1, p1["raw_to_voxel"]))[:len(coord)]
  raw2 = np.asarray(ptv3.to_raw_points(out2, p2["raw_to_voxel"]))[:len(coord)]
  np.testing.assert_allclose(raw2, raw1[perm], rtol=1e-5, atol=1e-6)
  # The same cloud in a bigger bucket gives the same features.
  s3, p3 = _padded(coord, caps=(2048, 2048, 1024, 512, 256), raw_cap=2048)
  out3, _ = _apply(params, feat(s3, f, 2048), p3)
  np.testing.assert_allclose(np.asarray(out3)[:len(coord)], np.asarray(out1)[:len(coord)],
                             rtol=1e-5, atol=1e-6)


def test_same_bucket_does_not_recompile(params):
  fn = jax.jit(lambda p, f, t: ptv3.Sonata(SMALL).apply({"params": p}, f, t)[0])
  for seed in (5, 6):
    s, padded = _padded(_cloud(seed, n=400 + 50 * seed))
    fn(params, _feat(s, 1024), padded).block_until_ready()
  assert fn._cache_size() == 1


def test_every_parameter_gets_a_finite_nonzero_gradient(params):
  s, padded = _padded(_cloud(7))
  feat = _feat(s, 1024)

  def loss(p):
    out, _ = ptv3.Sonata(SMALL).apply({"params": p}, feat, padded, deterministic=False,
                                      rngs={"dropout": jax.random.key(1)})
    return jnp.sum(jnp.sin(out))

  with traced_as_training():
    grads = jax.jit(jax.grad(loss))(params)
  for path, g in jax.tree_util.tree_flatten_with_path(grads)[0]:
    g = np.asarray(g)
    assert np.isfinite(g).all() and np.abs(g).max() > 0, jax.tree_util.keystr(path)


def test_remat_and_1088_variants_run():
  s, padded = _padded(_cloud(8))
  for cfg in (SMALL.__class__(**{**SMALL.__dict__, "remat": True}),
              SMALL.__class__(**{**SMALL.__dict__, "upcast": "1088"})):
    model = ptv3.Sonata(cfg)
    p = jax.jit(model.init)(jax.random.key(0), _feat(s, 1024), padded)["params"]
    assert p["out_proj"]["kernel"].shape[0] == cfg.upcast_channels
    with traced_as_training():
      g = jax.jit(jax.grad(lambda p: jnp.sum(model.apply({"params": p}, _feat(s, 1024),
                                                         padded)[0])))(p)
    assert np.isfinite(np.asarray(jax.tree.leaves(g)[0])).all()


def _upstream_state(config, rng):
  """A state dict with Sonata's key set and PyTorch shapes for `config`, random values."""
  r = lambda *shape: rng.normal(size=shape).astype(np.float32)
  c0 = config.channels[0]
  sd = {"embedding.mask_token": r(1, c0), "embedding.stem.linear.weight": r(c0, 9),
        "embedding.stem.linear.bias": r(c0), "embedding.stem.norm.weight": r(c0),
        "embedding.stem.norm.bias": r(c0)}
  for s, (c, depth) in enumerate(zip(config.channels, config.depths)):
    if s:
      sd |= {f"enc.enc{s}.down.proj.weight": r(c, config.channels[s - 1]),
             f"enc.enc{s}.down.proj.bias": r(c), f"enc.enc{s}.down.norm.0.weight": r(c),
             f"enc.enc{s}.down.norm.0.bias": r(c)}
    for i in range(depth):
      p = f"enc.enc{s}.block{i}."
      sd |= {p + "cpe.0.weight": r(c, 3, 3, 3, c), p + "cpe.0.bias": r(c),
             p + "cpe.1.weight": r(c, c), p + "cpe.1.bias": r(c), p + "cpe.2.weight": r(c),
             p + "cpe.2.bias": r(c), p + "norm1.0.weight": r(c), p + "norm1.0.bias": r(c),
             p + "attn.qkv.weight": r(3 * c, c), p + "attn.qkv.bias": r(3 * c),
             p + "attn.proj.weight": r(c, c), p + "attn.proj.bias": r(c),
             p + "norm2.0.weight": r(c), p + "norm2.0.bias": r(c),
             p + "mlp.0.fc1.weight": r(4 * c, c), p + "mlp.0.fc1.bias": r(4 * c),
             p + "mlp.0.fc2.weight": r(c, 4 * c), p + "mlp.0.fc2.bias": r(c)}
  return sd


def test_full_sonata_key_set_and_parameter_count():
  """453 upstream tensors, 108,461,376 values including mask_token (reference note, measured),
  and the converter maps exactly those names onto the full model's params with matching shapes."""
  config = ptv3.PTv3Config()
  sd = _upstream_state(config, np.random.default_rng(0))
  assert len(sd) == 453 and sum(v.size for v in sd.values()) == 108_461_376
  rules = convert_sonata._rules(config)
  assert {src for src, _ in rules.values()} == set(sd) - {"embedding.mask_token"}
  shapes = jax.eval_shape(lambda: convert_sonata._init(config))
  flat = {tuple(k.key for k in p): v.shape for p, v in jax.tree_util.tree_flatten_with_path(shapes)[0]}
  assert set(flat) - set(rules) == set(convert_sonata.NEW_PARAMS)
  for path, (src, fn) in rules.items():
    assert fn(np.zeros(sd[src].shape, np.float32)).shape == flat[path], src


def test_converter_round_trip_and_spconv_kernel_layout():
  cfg = SMALL
  sd = _upstream_state(cfg, np.random.default_rng(1))
  params, count = convert_sonata.convert({"config": {}, "state_dict": sd}, cfg)
  assert count == sum(v.size for k, v in sd.items() if k != "embedding.mask_token")
  b = params["stage_3_block_1"]
  np.testing.assert_array_equal(b["qkv"]["kernel"], sd["enc.enc3.block1.attn.qkv.weight"].T)
  np.testing.assert_array_equal(params["down_2"]["norm"]["scale"], sd["enc.enc2.down.norm.0.weight"])
  # spconv semantics: out[p] = b + sum_d W[:, dx+1, dy+1, dz+1, :] in[p + d].
  w = sd["enc.enc0.block0.cpe.0.weight"]
  grid = np.array(list(itertools.product(range(3), repeat=3)))
  feats = np.random.default_rng(2).normal(size=(27, cfg.channels[0])).astype(np.float32)
  from drs_vpt_jax.models.ptv3_host import tables
  cols = np.concatenate([feats, np.zeros((1, feats.shape[1]), np.float32)])[tables.neighbour_table(grid)]
  ours = cols.reshape(27, -1) @ params["stage_0_block_0"]["cpe_conv"]["kernel"]
  lookup = {tuple(c): i for i, c in enumerate(grid)}
  for p_idx, c in enumerate(grid):
    ref = np.zeros(cfg.channels[0], np.float32)
    for d in itertools.product([-1, 0, 1], repeat=3):
      q = lookup.get(tuple(c + np.array(d)))
      if q is not None:
        ref += w[:, d[0] + 1, d[1] + 1, d[2] + 1, :] @ feats[q]
    np.testing.assert_allclose(ours[p_idx], ref, rtol=1e-4, atol=1e-4)
  with pytest.raises(KeyError, match="enc.enc1.block0.cpe.1.bias"):
    convert_sonata.convert({k: v for k, v in sd.items() if k != "enc.enc1.block0.cpe.1.bias"}, cfg)


def test_sonata_cli_reads_config_and_state_dict(tmp_path):
  torch = pytest.importorskip("torch")
  from drs_vpt_jax.convert.__main__ import main
  from drs_vpt_jax.convert.io import load_params
  sd = _upstream_state(SMALL, np.random.default_rng(3))
  ckpt = {"config": {"in_channels": 9, "enc_channels": list(SMALL.channels),
                     "enc_depths": list(SMALL.depths), "enc_num_head": list(SMALL.heads),
                     "enc_mode": True, "order": ["z", "z-trans", "hilbert", "hilbert-trans"]},
          "state_dict": {k: torch.from_numpy(v) for k, v in sd.items()}}
  torch.save(ckpt, tmp_path / "sonata.pth")
  assert main(["sonata", "--src", str(tmp_path / "sonata.pth"), "--out", str(tmp_path / "out")]) == 0
  params, meta = load_params(str(tmp_path / "out"))
  assert meta["config"]["channels"] == list(SMALL.channels)
  np.testing.assert_array_equal(params["stage_4_block_0"]["fc2"]["bias"], sd["enc.enc4.block0.mlp.0.fc2.bias"])


def test_bf16_compute_stays_finite(params):
  s, padded = _padded(_cloud(9))
  cfg = ptv3.PTv3Config(**{**SMALL.__dict__, "dtype": jnp.bfloat16})
  out, _ = jax.jit(lambda p, f, t: ptv3.Sonata(cfg).apply({"params": p}, f, t))(params, _feat(s, 1024), padded)
  ref, _ = _apply(params, _feat(s, 1024), padded)
  assert out.dtype == jnp.float32 and np.isfinite(np.asarray(out)).all()
  assert np.abs(np.asarray(out) - np.asarray(ref)).max() < 0.1 * np.abs(np.asarray(ref)).max()


def test_submanifold_conv_per_offset_equals_one_matmul():
  """The accelerator form of the xCPE conv (27 gathers and matmuls) equals the CPU form (one
  [N, 27C] gather and matmul), missing neighbours included; fp32, tolerance 1e-5 (summation
  order only)."""
  from drs_vpt_jax.models.ptv3 import _conv_as_one_matmul, _conv_per_offset
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(50, 6)), jnp.float32)
  neighbours = jnp.asarray(rng.integers(0, 51, size=(50, 27)), jnp.int32)  # 50: no neighbour
  kernel = jnp.asarray(rng.normal(size=(27 * 6, 5)), jnp.float32)
  bias = jnp.asarray(rng.normal(size=5), jnp.float32)
  np.testing.assert_allclose(np.asarray(_conv_per_offset(x, neighbours, kernel, bias)),
                             np.asarray(_conv_as_one_matmul(x, neighbours, kernel, bias)),
                             rtol=1e-5, atol=1e-5)
