"""benchmarks/step_profile.py reads a compiled module's operations as the model's parts: the
named scope of a forward op and of its transpose, fusions by what they fuse."""

import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "benchmarks"))
import step_profile  # noqa: E402


def test_ops_are_attributed_to_their_scope_pass_and_kind():
  def objective(table, index, w):
    with jax.named_scope("refine"):
      rows = table[index]  # a gather forward, a scatter-add backward
    return jnp.sum(jnp.tanh(rows @ w))

  args = (jnp.ones((100, 8)), jnp.arange(50) % 100, jnp.ones((8, 8)))
  hlo = jax.jit(jax.grad(objective)).lower(*args).compile().as_text()
  instructions, computations = step_profile.parse_module(hlo)
  seen = {step_profile.classify(info, computations) for info in instructions.values()}
  kinds = {(part, phase, kind.split(": ")[-1]) for part, phase, kind in seen}
  assert ("refine", "forward", "gather") in kinds
  assert ("refine", "backward", "scatter") in kinds
  assert ("other", "forward", "dot") in kinds  # the matmul is outside the scope
  assert not step_profile._element("refine", "jit(f)/jvp(refinement)/gather")
  assert step_profile._element("_encode_scan", "jit(step)/jvp(DRSVPT)/DRSVPT._encode_scan/x")
