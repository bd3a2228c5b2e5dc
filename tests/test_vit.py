"""DINOv2 in Flax against HF transformers (torch CPU, random weights) and torch's resampler."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from drs_vpt_jax import optim  # noqa: E402
from drs_vpt_jax.convert import dinov2 as convert_dinov2  # noqa: E402
from drs_vpt_jax.models import pos_embed  # noqa: E402
from drs_vpt_jax.models.vit import DinoV2, ViTConfig, variant  # noqa: E402

torch.manual_seed(0)


def _rel_err(a, b):
  return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


@pytest.mark.parametrize("hw", [(28, 37), (37, 28), (12, 37), (24, 37), (37, 37), (16, 20)])
def test_resampler_matches_torch_scale_factor_and_antialias(hw):
  table = torch.randn(1, 64, 37, 37, dtype=torch.float64)
  flat = jnp.asarray(table[0].permute(1, 2, 0).reshape(37 * 37, 64).numpy(), jnp.float32)
  h, w = hw
  if hw != (37, 37):
    ref = torch.nn.functional.interpolate(table, scale_factor=((h + 0.1) / 37, (w + 0.1) / 37),
                                          mode="bicubic", antialias=False)
    got = pos_embed.resample_patch_embedding(flat, hw, antialias=False)
    assert _rel_err(got, ref[0].permute(1, 2, 0).reshape(h * w, 64).numpy()) <= 1e-5
  ref_aa = torch.nn.functional.interpolate(table, size=hw, mode="bicubic", antialias=True)
  got_aa = pos_embed.resample_patch_embedding(flat, hw, antialias=True)
  assert _rel_err(got_aa, ref_aa[0].permute(1, 2, 0).reshape(h * w, 64).numpy()) <= 1e-5


def test_full_grid_is_returned_unchanged():
  table = jnp.arange(37 * 37 * 2, dtype=jnp.float32).reshape(37 * 37, 2)
  for aa in (False, True):
    assert pos_embed.resample_patch_embedding(table, (37, 37), aa) is table


def _randomize(model):
  """Random weights everywhere, including LayerScale, LayerNorm affine and biases."""
  with torch.no_grad():
    for name, p in model.named_parameters():
      if "lambda1" in name or name.endswith("norm1.weight") or name.endswith("norm2.weight") \
          or name.endswith("layernorm.weight"):
        p.uniform_(0.5, 1.5)
      elif name.endswith("bias"):
        p.normal_(0, 0.1)
      else:
        p.normal_(0, 0.05)
  return model.eval()


def _hf_model(width, depth, heads, registers=0):
  kw = dict(hidden_size=width, num_hidden_layers=depth, num_attention_heads=heads,
            image_size=518, patch_size=14, layerscale_value=1.0, layer_norm_eps=1e-6)
  if registers:
    cfg = transformers.Dinov2WithRegistersConfig(num_register_tokens=registers, **kw)
    return _randomize(transformers.Dinov2WithRegistersModel(cfg)), registers
  return _randomize(transformers.Dinov2Model(transformers.Dinov2Config(**kw))), 0


def _run_both(model, registers, hw=(518, 518), config=None):
  state = {k: v.numpy() for k, v in model.state_dict().items()}
  params, report = convert_dinov2.convert(state, config)
  assert report.layout == "hf"
  x = torch.randn(1, 3, *hw)
  with torch.no_grad():
    ref = model(pixel_values=x).last_hidden_state[:, 1 + registers:].numpy()
  images = jnp.asarray(x.permute(0, 2, 3, 1).numpy())
  got, _ = jax.jit(lambda p, im: DinoV2(report.config).apply({"params": p}, im))(params, images)
  return got.reshape(ref.shape), ref, report


@pytest.mark.parametrize("registers", [0, 4])
def test_reduced_model_matches_hf_transformers(registers):
  model, registers = _hf_model(64, 2, 4, registers)
  # Heads cannot be read off the weights; a non-standard width needs the config.
  got, ref, report = _run_both(model, registers, config=ViTConfig(64, 2, 4, 256, registers=registers))
  assert convert_dinov2.infer_config(convert_dinov2._to_hub_names(
      {k: v.numpy() for k, v in model.state_dict().items()})).registers == registers
  assert _rel_err(got, ref) <= 1e-4


def test_vit_s14_matches_hf_transformers_at_518():
  model, _ = _hf_model(384, 12, 6)
  got, ref, report = _run_both(model, 0)
  assert report.config == variant("S")
  assert report.num_params == 22_056_576 - 384  # hub ViT-S/14 state dict minus mask_token
  assert _rel_err(got, ref) <= 1e-4


def _hub_state(config: ViTConfig, rng) -> dict:
  """A state dict with exactly the torch-hub key set of `config`, random values."""
  c, r = config.width, rng.standard_normal
  s = {"cls_token": r((1, 1, c)), "pos_embed": r((1, 1370, c)), "mask_token": r((1, c)),
       "patch_embed.proj.weight": r((c, 3, 14, 14)), "patch_embed.proj.bias": r(c),
       "norm.weight": r(c), "norm.bias": r(c)}
  if config.registers:
    s["register_tokens"] = r((1, config.registers, c))
  for i in range(config.depth):
    b = f"blocks.{i}."
    s |= {b + "norm1.weight": r(c), b + "norm1.bias": r(c), b + "norm2.weight": r(c),
          b + "norm2.bias": r(c), b + "attn.qkv.weight": r((3 * c, c)), b + "attn.qkv.bias": r(3 * c),
          b + "attn.proj.weight": r((c, c)), b + "attn.proj.bias": r(c), b + "ls1.gamma": r(c),
          b + "ls2.gamma": r(c)}
    if config.swiglu:
      s |= {b + "mlp.w12.weight": r((2 * config.mlp_hidden, c)),
            b + "mlp.w12.bias": r(2 * config.mlp_hidden),
            b + "mlp.w3.weight": r((c, config.mlp_hidden)), b + "mlp.w3.bias": r(c)}
    else:
      s |= {b + "mlp.fc1.weight": r((config.mlp_hidden, c)), b + "mlp.fc1.bias": r(config.mlp_hidden),
            b + "mlp.fc2.weight": r((c, config.mlp_hidden)), b + "mlp.fc2.bias": r(c)}
  return {k: np.asarray(v, np.float32) for k, v in s.items()}


def _hub_to_hf(state: dict, legacy: bool) -> dict:
  """The same weights under transformers names (4.x `legacy` or 5.x)."""
  out = {}
  for k, v in state.items():
    if k.startswith("blocks."):
      i, rest = k.split(".", 2)[1:]
      p = f"encoder.layer.{i}."
      if rest.startswith("attn.qkv."):
        kind = rest.rsplit(".", 1)[1]
        names = ("attention.attention.query", "attention.attention.key",
                 "attention.attention.value") if legacy else (
                     "attention.q_proj", "attention.k_proj", "attention.v_proj")
        for name, part in zip(names, np.split(v, 3, 0)):
          out[f"{p}{name}.{kind}"] = part
      elif rest.startswith("mlp.w12."):
        kind = rest.rsplit(".", 1)[1]
        if legacy:
          out[f"{p}mlp.weights_in.{kind}"] = v
        else:
          gate, up = np.split(v, 2, 0)
          out[f"{p}mlp.gate_proj.{kind}"], out[f"{p}mlp.up_proj.{kind}"] = gate, up
      else:
        rest = (rest.replace("attn.proj", "attention.output.dense" if legacy else "attention.o_proj")
                .replace("ls1.gamma", "layer_scale1.lambda1").replace("ls2.gamma", "layer_scale2.lambda1")
                .replace("mlp.w3", "mlp.weights_out" if legacy else "mlp.down_proj"))
        out[p + rest] = v
    else:
      out[{"cls_token": "embeddings.cls_token", "pos_embed": "embeddings.position_embeddings",
           "mask_token": "embeddings.mask_token", "register_tokens": "embeddings.register_tokens",
           "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
           "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
           "norm.weight": "layernorm.weight", "norm.bias": "layernorm.bias"}[k]] = v
  return out


SMALL = [ViTConfig(32, 2, 2, 128), ViTConfig(32, 2, 2, 88, swiglu=True, registers=4)]


@pytest.mark.parametrize("config", SMALL, ids=["gelu", "swiglu_reg4"])
def test_converter_round_trip_every_layout(config):
  hub = _hub_state(config, np.random.default_rng(0))
  params, report = convert_dinov2.convert(hub, config)
  assert report.layout == "hub" and report.dropped == ("mask_token",)
  assert report.num_params == sum(v.size for k, v in hub.items() if k != "mask_token")
  # Every tensor lands where it should, transformed as documented.
  np.testing.assert_array_equal(params["patch_embed"]["kernel"],
                                hub["patch_embed.proj.weight"].transpose(2, 3, 1, 0))
  np.testing.assert_array_equal(params["blocks_1"]["attn"]["qkv"]["kernel"],
                                hub["blocks.1.attn.qkv.weight"].T)
  np.testing.assert_array_equal(params["blocks_0"]["ls2"], hub["blocks.0.ls2.gamma"])
  mlp_in = "w12" if config.swiglu else "fc1"
  np.testing.assert_array_equal(params["blocks_0"]["mlp"][mlp_in]["bias"],
                                hub[f"blocks.0.mlp.{mlp_in}.bias"])
  assert convert_dinov2.infer_config(hub) == dataclasses_replace_heads(config)
  flat = lambda p: jax.tree_util.tree_flatten_with_path(p)[0]
  for source in (_hub_to_hf(hub, legacy=True), _hub_to_hf(hub, legacy=False),
                 {"dinov2." + k: v for k, v in _hub_to_hf(hub, legacy=True).items()},
                 {**{"encoder.model." + k: v for k, v in hub.items()},
                  "info_sharing.norm.weight": np.ones(768, np.float32), "scale_token": np.ones(4)}):
    other, rep = convert_dinov2.convert(source, config)
    for (pa, a), (pb, b) in zip(flat(params), flat(other)):
      assert pa == pb
      np.testing.assert_array_equal(a, b)
    if rep.layout == "mapanything":
      assert rep.outside_scope == 2


def dataclasses_replace_heads(config):
  """infer_config derives heads from the head dim (64) for non-standard widths."""
  import dataclasses
  return dataclasses.replace(config, heads=config.width // 64)


def test_converter_rejects_missing_unexpected_and_misshaped_tensors():
  config = SMALL[0]
  hub = _hub_state(config, np.random.default_rng(1))
  with pytest.raises(KeyError, match="blocks.1.ls1.gamma"):
    convert_dinov2.convert({k: v for k, v in hub.items() if k != "blocks.1.ls1.gamma"}, config)
  with pytest.raises(KeyError, match="blocks.0.attn.q_norm.weight"):
    convert_dinov2.convert({**hub, "blocks.0.attn.q_norm.weight": np.ones(32)}, config)
  bad = dict(hub, **{"blocks.0.mlp.fc2.bias": np.ones(31, np.float32)})
  with pytest.raises(ValueError, match="blocks.0.mlp.fc2.bias"):
    convert_dinov2.convert(bad, config)
  with pytest.raises(ValueError, match="not a DINOv2 checkpoint"):
    convert_dinov2.convert({"foo": np.ones(3)})


def test_mapanything_v1_encoder_key_set_is_exactly_upstream():
  """The converter's ViT-L/14 source names and shapes equal MapAnything V1's encoder.model.*."""
  import os
  path = os.path.join(os.path.dirname(__file__), "data", "mapanything_v1_hf_keys.tsv")
  upstream = {}
  for line in open(path):
    if line.startswith("encoder.model."):
      key, shape = line.rstrip("\n").split("\t")
      upstream[key[len("encoder.model."):]] = tuple(int(s) for s in shape.strip("()").split(",") if s.strip())
  config = variant("L")
  ours = {source for source, _ in convert_dinov2._param_rules(config).values()}
  assert ours == set(upstream), (ours ^ set(upstream))
  shapes = convert_dinov2.expected_shapes(config)
  for path_, (source, fn) in convert_dinov2._param_rules(config).items():
    assert fn(np.zeros(upstream[source])).shape == shapes[path_], source


def test_cli_converts_safetensors_and_pth(tmp_path):
  from safetensors.numpy import save_file
  from drs_vpt_jax.convert.__main__ import main
  from drs_vpt_jax.convert.io import load_params
  config = ViTConfig(64, 2, 1, 256)
  hub = _hub_state(config, np.random.default_rng(2))
  save_file(_hub_to_hf(hub, legacy=True), str(tmp_path / "model.safetensors"))
  torch.save({"model": {k: torch.from_numpy(v) for k, v in hub.items()}}, tmp_path / "ckpt.pth")
  results = []
  for src in ("model.safetensors", "ckpt.pth"):
    out = tmp_path / ("out_" + src.split(".")[0])
    assert main(["dinov2", "--src", str(tmp_path / src), "--out", str(out)]) == 0
    params, meta = load_params(str(out))
    assert meta["num_params"] == sum(v.size for k, v in hub.items() if k != "mask_token")
    results.append(params)
  np.testing.assert_array_equal(results[0]["blocks_1"]["mlp"]["fc2"]["kernel"],
                                results[1]["blocks_1"]["mlp"]["fc2"]["kernel"])
  assert main(["dinov2", "--src", str(tmp_path / "missing.pth"), "--out", str(tmp_path)]) == 1


def test_frozen_encoder_gets_no_gradient_and_no_optimizer_state():
  config = ViTConfig(32, 1, 2, 64)
  images = jnp.ones((1, 28, 28, 3))
  # Jitted throughout: eagerly, every operation is a compile of its own.
  params = jax.jit(DinoV2(config).init)(jax.random.key(0), images)["params"]

  @functools.partial(jax.jit, static_argnums=1)
  @jax.grad
  def loss_grad(p, frozen):  # d sum(tokens^2) / d params
    tokens, taps = DinoV2(config, frozen=frozen).apply({"params": p}, images, layers=(0,))
    assert taps[0].shape == tokens.shape == (1, 2, 2, 32)
    return jnp.sum(tokens**2)

  g_frozen = loss_grad(params, True)
  assert all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(g_frozen))
  g = loss_grad(params, False)
  assert any(np.abs(np.asarray(x)).max() > 0 for x in jax.tree.leaves(g))

  tree = {"image_encoder": params, "head": {"w": jnp.ones(3)}}
  tx = optim.with_frozen(optax.adam(0.1), tree, [r"^image_encoder/"])
  state = jax.jit(tx.init)(tree)
  grads = jax.tree.map(jnp.ones_like, tree)
  updates, _ = jax.jit(tx.update)(grads, state, tree)
  assert all(np.all(np.asarray(u) == 0) for u in jax.tree.leaves(updates["image_encoder"]))
  assert np.all(np.asarray(updates["head"]["w"]) != 0)
  # Adam moments exist for the head only.
  moment_sizes = sum(x.size for x in jax.tree.leaves(state) if hasattr(x, "size"))
  assert moment_sizes < 2 * 3 + 10


def test_bad_image_size_is_rejected():
  with pytest.raises(ValueError, match="multiple of the patch size"):
    DinoV2(ViTConfig(32, 1, 2, 64)).init(jax.random.key(0), jnp.ones((1, 30, 28, 3)))
  with pytest.raises(ValueError, match="unknown DINOv2 variant"):
    variant("H")


def test_swiglu_model_matches_hf_transformers():
  """The ViT-g block type (SwiGLU FFN), reduced, against HF's use_swiglu_ffn model."""
  cfg = transformers.Dinov2Config(hidden_size=64, num_hidden_layers=2, num_attention_heads=4,
                                  image_size=518, patch_size=14, layerscale_value=1.0,
                                  layer_norm_eps=1e-6, use_swiglu_ffn=True)
  model = _randomize(transformers.Dinov2Model(cfg))
  got, ref, report = _run_both(model, 0, config=ViTConfig(64, 2, 4, 176, swiglu=True))
  assert _rel_err(got, ref) <= 1e-4


def test_bf16_compute_is_close_to_float32():
  config = ViTConfig(64, 2, 4, 256)
  images = jnp.asarray(np.random.default_rng(0).normal(size=(1, 56, 42, 3)), jnp.float32)
  params = jax.jit(DinoV2(config).init)(jax.random.key(0), images)["params"]
  forward = lambda dtype: jax.jit(DinoV2(config, dtype=dtype).apply)({"params": params}, images)
  (ref, _), (got, _) = forward(jnp.float32), forward(jnp.bfloat16)
  assert got.dtype == jnp.float32 and _rel_err(got, ref) < 0.05
