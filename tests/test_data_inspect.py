"""data.inspect on every source kind: the fixtures each reader's tests write in its release's
layout, and the shared real frames (KITTI: 15-18 % of each sweep in view, measured)."""

import json
import os

import pytest

import test_data_argoverse2
import test_data_dgp
import test_data_eth3d
import test_data_generic
import test_data_grandtour
import test_data_indoor
import test_data_kitti
import test_data_megadepth
import test_data_nuscenes
import test_data_oxford_spires
import test_data_pandaset
import test_data_scannetpp
import test_data_wai
import test_data_wildrgbd
from drs_vpt_jax.data import inspect
from drs_vpt_jax.data.sources import KINDS
from conftest import needs_realdata, realdata, require_realdata  # noqa: E402

REAL = realdata()


def _spires(root):
  test_data_oxford_spires._write(root)
  return root, [f"calibration={root}/sensor.yaml"]


# kind -> writer(root) -> (the reader's root, --option values)
WRITERS = {
    "kitti_object": lambda root: (require_realdata("kitti_object"), []),
    "kitti_raw": lambda root: (test_data_kitti.write_raw_day(root), []),
    "kitti_odometry": lambda root: (test_data_kitti._odometry_fixture(str(root)) and str(root),
                                    ['sequences=["00"]']),
    "nuscenes": lambda root: (test_data_nuscenes.build(root)["root"], []),
    "argoverse2": lambda root: (test_data_argoverse2._write_log(root) and str(root), []),
    "pandaset": lambda root: (test_data_pandaset._write_sequence(root) and str(root), []),
    "oxford_spires": _spires,
    "grandtour": lambda root: (test_data_grandtour._write(root) and str(root), []),
    "dgp": lambda root: (test_data_dgp._write(root) and str(root), []),
    "sevenscenes": lambda root: (test_data_indoor.write_kitchen(root),
                                 ["scene=redkitchen", f"cache_dir={root}/cache"]),
    "twelvescenes": lambda root: (test_data_indoor.write_room(root),
                                  ["room=office2/5a", f"cache_dir={root}/cache"]),
    # 1,000 scenes: items 0, 500, 999 (this command found seed 50,000 of the default 100,000
    # blind to its map cloud, since redrawn: docs/data.md).
    "synthetic": lambda root: (None, ['scenes={"image_hw": [56, 70], "map_hw": [30, 40]}',
                                      "size=1000"]),
    "generic": lambda root: (test_data_generic._folder(str(root / "a")) and None,
                             [f'folders=["{root}/a"]']),
    "wai": lambda root: (test_data_wai.write_scene(root) and str(root), [f"cache_dir={root}/c"]),
    "megadepth": lambda root: (test_data_megadepth.write_scene(root) and str(root), []),
    "eth3d": lambda root: (test_data_eth3d.write_scene(root) and str(root),
                           [f"cache_dir={root}/c"]),
    "wildrgbd": lambda root: (test_data_wildrgbd.write_scene(root) and str(root),
                              [f"cache_dir={root}/c"]),
    "scannetpp": lambda root: (test_data_scannetpp.write_scene(root) and str(root),
                               [f"cache_dir={root}/c"]),
}


def test_every_kind_has_a_fixture():
  assert sorted(WRITERS) == sorted(KINDS)


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_inspect_reads_each_kind_and_finds_the_scan_in_view(kind, tmp_path, capsys):
  root, options = WRITERS[kind](tmp_path)
  argv = ["--source", kind, "--samples", "3", "--pictures", "1", "--out", str(tmp_path / "out")]
  argv += ["--root", str(root)] if root else []
  argv += [a for o in options for a in ("--option", o)]
  assert inspect.main(argv) == 0, capsys.readouterr()
  summary = json.load(open(tmp_path / "out" / "summary.json"))
  assert summary["read"] >= 1 and not summary["failures"] and summary["in_view"][1] > 0
  assert any(f.startswith("item_") for f in os.listdir(tmp_path / "out"))
  assert f"{kind}: {summary['items']} items" in capsys.readouterr().out


@needs_realdata("kitti_object")
@needs_realdata("kitti_object_more")
def test_real_kitti_frames_of_both_folders():
  for folder in ("kitti_object", "kitti_object_more"):
    argv = ["--source", "kitti_object", "--root", os.path.join(REAL, folder)]
    assert inspect.main(argv) == 0


@needs_realdata("kitti_object")
@needs_realdata("kitti_object_more")
def test_bad_input_exits_nonzero(tmp_path, capsys):
  assert inspect.main(["--source", "pandaset", "--root", str(tmp_path / "none")]) == 2
  assert "cannot build the pandaset source" in capsys.readouterr().err
  assert inspect.main(["--source", "kitti_object", "--root", os.path.join(REAL, "kitti_object"),
                       "--option", "bogus"]) == 2
  root = test_data_pandaset._write_sequence(tmp_path)
  os.remove(os.path.join(root, "lidar", "01.pkl.gz"))
  assert inspect.main(["--source", "pandaset", "--root", str(tmp_path)]) == 1
  assert "item 1: pandaset: missing file" in capsys.readouterr().err


def test_every_problem_is_reported(tmp_path, capsys):
  """24 unreadable items (no poses, so no ground truth): the first 20 printed, the rest
  counted with where the whole list is; summary.json holds all of them."""
  for k in range(24):
    test_data_generic._folder(str(tmp_path / "scenes" / f"s{k:02d}"), with_poses=False)
  argv = ["--source", "generic", "--root", str(tmp_path / "scenes"), "--samples", "24"]
  assert inspect.main(argv) == 1
  err = capsys.readouterr().err
  assert err.count("problem: ") == 20 and "4 more problems (24 in all)" in err
  assert "rerun with --out" in err
  assert inspect.main(argv + ["--out", str(tmp_path / "out")]) == 1
  assert len(json.load(open(tmp_path / "out" / "summary.json"))["failures"]) == 24
  (tmp_path / "file").write_text("x")
  assert inspect.main(argv + ["--out", str(tmp_path / "file")]) == 2
  assert "exists and is not a folder" in capsys.readouterr().err
