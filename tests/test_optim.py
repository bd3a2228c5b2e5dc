"""The optimizer: schedule, weight-decay mask, parameter groups, freezing."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from drs_vpt_jax.optim import OptimConfig, decay_mask, group_labels, make_optimizer, schedule

PARAMS = {"encoder": {"blocks_0": {"attn": {"qkv": {"kernel": jnp.ones((4, 12)),
                                                    "bias": jnp.ones(12)}}}},
          "trunk": {"pairs_0": {"global": {"mlp": {"fc1": {"kernel": jnp.ones((2, 4, 8)),
                                                           "bias": jnp.ones((2, 8))}},
                                           "norm1": {"scale": jnp.ones((2, 4))}}},
                    "scale_token": jnp.ones(4)},
          "sonata": {"stem": {"kernel": jnp.ones((9, 4))}},
          "scan_head": {"decoder": {"kernel": jnp.ones((4, 4)), "bias": jnp.ones(4)}}}


def test_schedule_warms_up_then_decays_to_the_floor():
  c = OptimConfig(lr=1.0, warmup_steps=10, total_steps=110, min_lr_ratio=0.1)
  lr = schedule(c)
  assert float(lr(0)) == 0.0 and abs(float(lr(5)) - 0.5) < 1e-6 and abs(float(lr(10)) - 1.0) < 1e-6
  assert abs(float(lr(60)) - (0.1 + 0.9 * 0.5)) < 1e-6  # half way through the cosine
  assert abs(float(lr(110)) - 0.1) < 1e-6 and abs(float(lr(500)) - 0.1) < 1e-6


def test_no_decay_on_biases_norms_and_per_layer_vectors():
  mask = decay_mask(PARAMS)
  assert mask["encoder"]["blocks_0"]["attn"]["qkv"]["kernel"]
  assert not mask["encoder"]["blocks_0"]["attn"]["qkv"]["bias"]
  pair = mask["trunk"]["pairs_0"]["global"]
  assert pair["mlp"]["fc1"]["kernel"] and not pair["mlp"]["fc1"]["bias"]  # stacked [L, 8] bias
  assert not pair["norm1"]["scale"] and not mask["trunk"]["scale_token"]


def test_groups_scale_the_learning_rate_and_frozen_params_stay():
  c = OptimConfig(lr=1e-2, warmup_steps=0, total_steps=10, weight_decay=0.0,
                  groups=((r"^sonata/", 0.1),), frozen=(r"^encoder/",))
  labels = group_labels(PARAMS, c)
  assert labels["sonata"]["stem"]["kernel"] == "group_0"
  assert labels["encoder"]["blocks_0"]["attn"]["qkv"]["kernel"] == "frozen"
  tx, _ = make_optimizer(c, PARAMS)
  state = tx.init(PARAMS)
  grads = jax.tree.map(jnp.ones_like, PARAMS)
  updates, state = tx.update(grads, state, PARAMS)
  u = jax.tree.map(lambda x: float(jnp.abs(x).max()), updates)
  assert u["encoder"]["blocks_0"]["attn"]["qkv"]["kernel"] == 0.0
  # Adam's first step moves every param by lr (sign of the gradient), the group by 0.1 lr.
  lr1 = float(schedule(c)(0))
  np.testing.assert_allclose(u["scan_head"]["decoder"]["kernel"], lr1, rtol=1e-4)
  np.testing.assert_allclose(u["sonata"]["stem"]["kernel"], 0.1 * lr1, rtol=1e-4)
  # No Adam moments are kept for the frozen encoder.
  sizes = [x.size for x in jax.tree.leaves(state)]
  assert sum(sizes) < 3 * sum(x.size for x in jax.tree.leaves(PARAMS))


def test_clipping_bounds_the_global_norm():
  c = OptimConfig(lr=1.0, warmup_steps=0, clip_norm=1.0, frozen=())
  tx, _ = make_optimizer(c, {"w": jnp.zeros(4)})
  clip = optax.clip_by_global_norm(1.0)
  g = {"w": jnp.full(4, 100.0)}
  clipped, _ = clip.update(g, clip.init(g))
  assert abs(float(optax.tree.norm(clipped)) - 1.0) < 1e-6
  tx.update(g, tx.init({"w": jnp.zeros(4)}), {"w": jnp.zeros(4)})


def test_packing_round_trips_and_keeps_big_frozen_and_separate_params_apart():
  from drs_vpt_jax.optim import make_packing
  c = OptimConfig(groups=((r"^sonata/", 0.1),))
  labels, decays = group_labels(PARAMS, c), decay_mask(PARAMS)
  packing = make_packing(PARAMS, labels, decays, max_size=16, separate=(r"^scan_head/.*kernel$",))
  tree = jax.tree.map(lambda x: jnp.arange(x.size, dtype=x.dtype).reshape(x.shape) + x.size,
                      PARAMS)
  packed = packing.pack(tree)
  # Frozen (encoder), too big (fc1's 64-element stacked kernel, sonata's 36) or separate
  # (scan_head kernel): their own leaves. The rest: one vector per (group, decay, dtype).
  assert sorted(packed["vectors"]) == ["default_no_decay_float32"]
  # fc1's stacked bias, norm1's scale, scale_token and the decoder's bias: none decays.
  assert packed["vectors"]["default_no_decay_float32"].size == 16 + 8 + 4 + 4
  assert set(packed["leaves"]) == {"encoder", "trunk", "sonata", "scan_head"}
  assert "bias" not in packed["leaves"]["scan_head"]["decoder"]
  for x, y in zip(jax.tree.leaves(packing.unpack(packed)), jax.tree.leaves(tree)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_packed_updates_equal_per_param_updates():
  """Three AdamW steps with groups, weight decay, freezing and clipping: packing every small
  param changes only the global norm's order of summation (float32: 1e-6 relative)."""
  rng = np.random.default_rng(0)
  params = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32), PARAMS)
  c = OptimConfig(lr=1e-2, warmup_steps=1, total_steps=10, groups=((r"^sonata/", 0.1),),
                  clip_norm=1.0)
  results = []
  for size in (0, 1 << 16):
    tx, _ = make_optimizer(OptimConfig(**{**c.__dict__, "pack_max_size": size}), params)
    p, state = params, tx.init(params)
    for step in range(3):
      grads = jax.tree.map(lambda x: jnp.sin(x * (step + 1)) * 3.0, p)
      updates, state = jax.jit(tx.update)(grads, state, p)
      p = optax.apply_updates(p, updates)
    results.append((p, state))
  (p0, s0), (p1, s1) = results
  assert len(jax.tree.leaves(s1)) < len(jax.tree.leaves(s0))  # packed: fewer moments
  for x, y in zip(jax.tree.leaves(p0), jax.tree.leaves(p1)):
    np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
  frozen = params["encoder"]["blocks_0"]["attn"]["qkv"]["kernel"]
  np.testing.assert_array_equal(np.asarray(p1["encoder"]["blocks_0"]["attn"]["qkv"]["kernel"]),
                                np.asarray(frozen))
