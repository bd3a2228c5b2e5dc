"""MapAnything V1 -> DRS-VPT conversion on the exact upstream key set, and the combiner."""

import ast
import itertools
import json
import os

import jax
import numpy as np
import pytest

from drs_vpt_jax.convert import combine, dinov2 as convert_dinov2, mapanything
from drs_vpt_jax.convert.__main__ import main
from drs_vpt_jax.convert.io import load_params
from drs_vpt_jax.models import drs_vpt
from drs_vpt_jax.utils.tree import count

DATA = os.path.join(os.path.dirname(__file__), "data")
V1_TOTAL = 563_335_382  # parameters of MapAnything V1 (reference note 5.1; buffers not counted)
V1_GEOMETRIC = 63_285_208  # its six geometric-input encoders, which DRS-VPT drops


def _hub_tensors():
  """Every tensor of the V1 hub file with its exact shape (zeros; probes made distinct)."""
  tensors = {}
  for line in open(os.path.join(DATA, "mapanything_v1_hf_keys.tsv")):
    if line.startswith("#") or not line.strip():
      continue
    key, shape = line.rstrip("\n").split("\t")
    tensors[key] = np.zeros(ast.literal_eval(shape), np.float32)
  tensors["info_sharing.view_pos_table"][:] = np.tile([0.0, 1.0], 384)
  return tensors


PROBES = {  # source tensor -> (Flax path, how its value must arrive there)
    "info_sharing.self_attention_blocks.13.attn.qkv.weight":  # block 13 = pair 6, local
        (("trunk", "pairs_1", "local", "attn", "qkv", "kernel"), lambda x, y: y[0] == x.T),
    "info_sharing.self_attention_blocks.22.mlp.fc2.bias":  # block 22 = pair 11, global
        (("trunk", "pairs_2", "global", "mlp", "fc2", "bias"), lambda x, y: y[2] == x),
    "info_sharing.self_attention_blocks.0.norm1.weight":
        (("trunk", "pairs_0", "global", "norm1", "scale"), lambda x, y: y[0] == x),
    "dense_head.0.input_process.0.0.1.weight":  # ConvTranspose (in, out, k, k)
        (("dense_head", "resample_0", "kernel"), lambda x, y: y == x.transpose(0, 2, 3, 1)),
    "dense_head.0.input_process.3.0.1.weight":  # stride-2 conv (out, in, k, k)
        (("dense_head", "resample_3", "kernel"), lambda x, y: y == x.transpose(2, 3, 1, 0)),
    "dense_head.1.conv2.2.bias": (("dense_regressor", "conv3", "bias"), lambda x, y: y == x),
    "pose_head.res_conv.1.res_conv3.weight":  # 1x1 conv as a Dense
        (("pose_head", "res_1_2", "kernel"), lambda x, y: y == x[:, :, 0, 0].T),
    "scale_head.mlp.1.0.weight": (("scale_head", "mlp_1", "kernel"), lambda x, y: y == x.T),
    "scale_token": (("trunk", "scale_token"), lambda x, y: y == x),
    "encoder.model.blocks.7.attn.qkv.weight":
        (("encoder", "blocks_7", "attn", "qkv", "kernel"), lambda x, y: y == x.T),
}


@pytest.fixture(scope="module")
def converted():
  tensors = _hub_tensors()
  rng = np.random.default_rng(0)
  for name in PROBES:
    tensors[name] = rng.normal(size=tensors[name].shape).astype(np.float32)
  shapes = drs_vpt.param_shapes(drs_vpt.preset("full"))
  params, report = mapanything.convert(tensors, shapes)
  return tensors, shapes, params, report


def _at(tree, path):
  for k in path:
    tree = tree[k]
  return tree


def test_every_v1_tensor_is_placed_with_the_right_shape(converted):
  tensors, shapes, params, report = converted
  assert len(tensors) == 804
  assert report.num_tensors + len(report.dropped) == 804
  assert {k.split(".")[0] for k in report.dropped} == set(mapanything.GEOMETRIC_ENCODERS) | {
      "info_sharing"}
  assert report.num_params == V1_TOTAL - V1_GEOMETRIC == 500_050_174
  for path, value in jax.tree_util.tree_flatten_with_path(params)[0]:
    key = tuple(k.key for k in path)
    assert tuple(value.shape) == shapes[key], key
  for name, (path, ok) in PROBES.items():
    assert np.all(ok(tensors[name], _at(params, path))), name


def test_training_checkpoint_aliases_fold_onto_hub_names(converted):
  tensors = converted[0]
  with_aliases = dict(tensors)
  for line in open(os.path.join(DATA, "mapanything_v1_key_aliases.txt")):
    if line.startswith("#") or " <= " not in line:
      continue
    hub, aliases = line.split(" <= ")
    for alias in ast.literal_eval(aliases.strip()):
      with_aliases[alias] = tensors[hub.strip()]
  assert len(with_aliases) == 880
  names, folded = mapanything.canonical_names(with_aliases)
  assert folded == 76 and names.keys() == tensors.keys()
  with_aliases["dpt_regressor_head.conv1.bias"] = np.ones(128, np.float32)  # a different tensor
  with pytest.raises(ValueError, match="alias"):
    mapanything.canonical_names(with_aliases)


def test_missing_unexpected_and_misshaped_tensors_are_named(converted):
  tensors, shapes = converted[:2]
  broken = {k: v for k, v in tensors.items() if k != "pose_head.fc_t.bias"}
  with pytest.raises(KeyError, match="pose_head.fc_t.bias"):
    mapanything.convert(broken, shapes)
  broken = dict(tensors, **{"pose_head.extra.weight": np.zeros(3, np.float32)})
  with pytest.raises(KeyError, match="pose_head.extra.weight"):
    mapanything.convert(broken, shapes)
  broken = dict(tensors, **{"scale_head.proj.weight": np.zeros((196, 700), np.float32)})
  with pytest.raises(ValueError, match="scale_head.proj.weight"):
    mapanything.convert(broken, shapes)


def test_combine_reports_provenance(converted):
  params = converted[2]
  fresh = drs_vpt.abstract_params(drs_vpt.preset("full"))  # the fixture's, cached
  merged, source = combine.combine(fresh, mapanything=params)
  totals = combine.summarize(merged, source)
  assert totals["mapanything"] == 500_050_174
  assert totals["mapanything (copies)"] == 787_200 + 2_048 + 5_531_911
  assert sum(totals.values()) == count(fresh)
  assert source["scan_pose_head/fc_t/kernel"] == "mapanything (copy of pose_head/fc_t/kernel)"
  assert merged["scan_pose_head"]["res_1_2"]["kernel"] is params["pose_head"]["res_1_2"]["kernel"]
  assert source["sonata/out_proj/kernel"] == "fresh" and source["fusion/gate/kernel"] == "fresh"


def test_combine_sonata_keeps_its_new_projection_fresh():
  fresh = drs_vpt.init_params(drs_vpt.preset("tiny"), jax.random.key(0))["params"]
  pretrained = jax.tree.map(lambda x: x + 1.0, fresh["sonata"])
  merged, source = combine.combine(fresh, sonata=pretrained)
  np.testing.assert_array_equal(merged["sonata"]["out_proj"]["kernel"],
                                fresh["sonata"]["out_proj"]["kernel"])
  np.testing.assert_array_equal(merged["sonata"]["stem_linear"]["kernel"],
                                pretrained["stem_linear"]["kernel"])
  assert source["sonata/stem_linear/kernel"] == "sonata"
  bad = dict(pretrained, stem_linear={"kernel": np.zeros((3, 3)), "bias": np.zeros(3)})
  with pytest.raises(ValueError, match="sonata/stem_linear/kernel"):
    combine.combine(fresh, sonata=bad)


def _source_shape(fn, flax_shape):
  """A PyTorch-side shape that `fn` maps to flax_shape (rules only transpose or squeeze)."""
  candidates = list(itertools.permutations(flax_shape))
  if len(flax_shape) == 2:
    candidates.append((flax_shape[1], flax_shape[0], 1, 1))

  def fits(c):
    try:
      return fn(np.zeros(c)).shape == tuple(flax_shape)
    except IndexError:
      return False

  return next(c for c in candidates if fits(c))


def _tiny_hub_file(path, config):
  """A MapAnything-layout safetensors file for the tiny preset's shapes."""
  from safetensors.numpy import save_file
  shapes = drs_vpt.param_shapes(config)
  rng = np.random.default_rng(0)
  tensors = {}
  rules = mapanything.trunk_rules(config.trunk) | mapanything.head_rules()
  for p, (source, fn) in rules.items():
    names = source if isinstance(source, tuple) else (source,)
    shape = shapes[p][1:] if isinstance(source, tuple) else shapes[p]
    for name in names:
      tensors[name] = rng.normal(size=_source_shape(fn, shape)).astype(np.float32)
  for p, (source, fn) in convert_dinov2._param_rules(config.encoder).items():
    tensors["encoder.model." + source] = rng.normal(
        size=_source_shape(fn, shapes[("encoder",) + p])).astype(np.float32)
  tensors["depth_encoder.conv_in.weight"] = np.zeros((4, 1, 3, 3), np.float32)  # dropped
  save_file(tensors, path)
  return tensors


def test_cli_converts_and_combines(tmp_path, capsys):
  tiny = drs_vpt.preset("tiny")
  src = str(tmp_path / "model.safetensors")
  tensors = _tiny_hub_file(src, tiny)
  assert main(["mapanything", "--src", src, "--out", str(tmp_path / "ma"), "--preset", "tiny"]) == 0
  assert "1 dropped: depth_encoder" in capsys.readouterr().out
  assert main(["init", "--preset", "tiny", "--mapanything", str(tmp_path / "ma"),
               "--out", str(tmp_path / "init")]) == 0
  params, meta = load_params(str(tmp_path / "init"))
  provenance = json.load(open(tmp_path / "init" / "provenance.json"))
  assert provenance["trunk/pairs_0/global/attn/qkv/kernel"] == "mapanything"
  assert provenance["point_pyramid/out_0/kernel"] == "fresh"
  np.testing.assert_array_equal(params["scale_head"]["proj"]["kernel"],
                                tensors["scale_head.proj.weight"].T)
  assert sum(meta["values_by_source"].values()) == count(params)
  assert main(["mapanything", "--src", str(tmp_path / "missing.safetensors"),
               "--out", str(tmp_path / "x")]) == 1
