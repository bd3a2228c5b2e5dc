r"""How much of each synthetic scene's scan its camera sees, before and after the redraw.

  python benchmarks/scene_view.py [--first 0] [--count 10000] [--heldout 64]

For the `synthetic` training config's scenes (configs/mix.py: 112 x 154, 16-beam LiDAR sweeps
in streets, 3-view map clouds in rooms), seeds first.. first+count and the held-out ones: the
share of each scan's points in camera 0's image at the truth (`synthetic.in_view_share`) with
the first camera the seed draws (`MAX_CAMERAS = 1`, the generator before version 2) and with
the redraw (camera 0 drawn again while it sees under `MIN_IN_VIEW`). Prints JSON: counts below
1 / 2 / 5 %, the lowest and median shares, and the seeds the redraw changed.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main():
  parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  parser.add_argument("--first", type=int, default=0)
  parser.add_argument("--count", type=int, default=10_000)
  parser.add_argument("--heldout", type=int, default=64)
  args = parser.parse_args()
  from train import load_config  # benchmarks/train.py, next to this script
  from drs_vpt_jax.data import synthetic
  scenes = load_config("configs/mix.py:synthetic", []).data.sources.synthetic.scenes.to_dict()
  config = synthetic.SyntheticConfig(**{k: tuple(v) if isinstance(v, list) else v
                                        for k, v in scenes.items()})
  start = time.perf_counter()
  result = {"benchmark": "scene_view", "date": time.strftime("%Y-%m-%d"),
            "min_in_view": synthetic.MIN_IN_VIEW}
  for split, seeds in (("train", range(args.first, args.first + args.count)),
                       ("heldout", range(synthetic.HELD_OUT_START,
                                         synthetic.HELD_OUT_START + args.heldout))):
    cameras, synthetic.MAX_CAMERAS = synthetic.MAX_CAMERAS, 1
    before = {s: synthetic.in_view_share(synthetic.render_sample(s, config)) for s in seeds}
    synthetic.MAX_CAMERAS = cameras
    after = dict(before) | {s: synthetic.in_view_share(synthetic.render_sample(s, config))
                            for s, v in before.items() if v < synthetic.MIN_IN_VIEW}
    stats = lambda d: {"below_1pct": sum(v < 0.01 for v in d.values()),
                       "below_2pct": sum(v < 0.02 for v in d.values()),
                       "below_5pct": sum(v < 0.05 for v in d.values()),
                       "lowest": min(d.values()), "median": float(np.median(list(d.values())))}
    result[split] = {"seeds": len(before), "before": stats(before), "after": stats(after),
                     "redrawn": {s: [round(before[s], 4), round(after[s], 4)]
                                 for s in before if before[s] < synthetic.MIN_IN_VIEW}}
    print(json.dumps({split: result[split]}), flush=True)
  result["seconds"] = time.perf_counter() - start
  print(json.dumps(result, indent=1))


if __name__ == "__main__":
  main()
