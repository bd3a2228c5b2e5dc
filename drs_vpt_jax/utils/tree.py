"""Small pytree helpers shared by models and converters."""

from __future__ import annotations

import jax

Path = tuple[str, ...]


def flat_shapes(tree) -> dict[Path, tuple[int, ...]]:
  """{path: shape} of a params tree (arrays or ShapeDtypeStructs), paths of dict keys."""
  return {tuple(k.key for k in path): tuple(leaf.shape)
          for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def count(tree) -> int:
  """Number of values in a tree."""
  return sum(int(x.size) for x in jax.tree.leaves(tree))
