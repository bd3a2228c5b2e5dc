"""`register` on bad input, as a new user meets it: one table of cases through `register.main`.

Each case must exit 2 with a message that names the input ("error: ..." naming the flag or
file), print no traceback, and write no pose.json and no picture. None of them reaches the
model: the inputs are refused before any registration runs (the model runner is replaced by a
failure). The real KITTI frame 000001 is the good input each case spoils one thing of.
"""

import os

import numpy as np
import pytest
from PIL import Image

from conftest import needs_realdata, realdata
from drs_vpt_jax import register

pytestmark = needs_realdata("kitti_object")
REAL = realdata("kitti_object", "training")
SCAN, IMAGE, CALIB = (os.path.join(REAL, d, "000001" + e) for d, e in
                      (("velodyne", ".bin"), ("image_2", ".png"), ("calib", ".txt")))
PICTURES = ("pose.json", "overlay.png", "similarity.png", "features.png", "confidence.png")


def _text(path, text):
  path.write_text(text)
  return str(path)


def _npy(path, points):
  np.save(path, np.asarray(points, np.float32))
  return str(path)


def _calib(tmp, edit):
  lines = [edit(line) for line in open(CALIB).read().splitlines()]
  return _text(tmp / "calib.txt", "\n".join(x for x in lines if x is not None) + "\n")


def _image(tmp, op):
  image = Image.open(IMAGE)
  (op(image)).save(tmp / "image.png")
  return str(tmp / "image.png")


def _pose(tmp, text):
  return _text(tmp / "pose.txt", text)


def _p2(value):
  return lambda line: line.replace(line.split()[1], value, 1) if line.startswith("P2:") else line


# name -> (argv changes of the good input: {flag: value or [values] or None to drop}, words of
# the message). Values are callables of tmp_path where they write a file.
CASES = {
    # the scan
    "scan_missing": ({"--scan": lambda t: str(t / "none.bin")}, "none.bin"),
    "scan_empty": ({"--scan": lambda t: _npy(t / "s.npy", np.zeros((0, 3)))}, "holds no points"),
    "scan_nan": ({"--scan": lambda t: _npy(t / "s.npy", np.full((50, 3), np.nan))},
                 "NaN or infinite"),
    "scan_two_columns": ({"--scan": lambda t: _npy(t / "s.npy", np.ones((50, 2)))}, "s.npy"),
    "scan_bin_odd_size": ({"--scan": lambda t: str(_bytes(t / "s.bin", 4 * 4 * 10 + 4))}, "s.bin"),
    "scan_unknown_format": ({"--scan": lambda t: _text(t / "s.xyz", "1 2 3\n")}, "s.xyz"),
    "scan_is_a_folder": ({"--scan": lambda t: str(t)}, str("--scan")),
    "scan_text_as_npy": ({"--scan": lambda t: _text(t / "s.npy", "not numpy")}, "s.npy"),
    "scan_truncated_ply": ({"--scan": lambda t: _text(t / "s.ply", "ply\nformat ascii 1.0\n"
                                                      "element vertex 5\nproperty float x\n"
                                                      "property float y\nproperty float z\n"
                                                      "end_header\n1 2 3\n")}, "s.ply"),
    "scan_columns_wrong": ({"--scan-columns": "3"}, "--scan"),
    # the images
    "image_missing": ({"--image": lambda t: str(t / "none.png")}, "none.png"),
    "image_not_an_image": ({"--image": lambda t: _text(t / "i.png", "text")}, "i.png"),
    "image_empty_file": ({"--image": lambda t: _text(t / "i.png", "")}, "i.png"),
    "images_of_two_sizes": ({"--image": lambda t: [IMAGE, _image(t, lambda i: i.resize((600, 200)))]},
                            "share one size"),
    "image_halved": ({"--image": lambda t: _image(t, lambda i: i.resize((621, 188)))},
                     "621 x 188) and"),
    "image_cropped": ({"--image": lambda t: _image(t, lambda i: i.crop((0, 0, 700, 375)))},
                      "calibration is for another image size"),
    "image_tiny": ({"--image": lambda t: _image(t, lambda i: i.resize((8, 8)))},
                   "8 x 8) and"),
    # the calibration
    "calib_missing": ({"--calib": lambda t: str(t / "none.txt")}, "none.txt"),
    "calib_binary": ({"--calib": lambda t: IMAGE}, "is not a text file"),
    "calib_fx_zero": ({"--calib": lambda t: _calib(t, _p2("0"))}, "fx, fy > 0"),
    "calib_fx_negative": ({"--calib": lambda t: _calib(t, _p2("-7.2e2"))}, "fx, fy > 0"),
    "calib_without_p2": ({"--calib": lambda t: _calib(
        t, lambda line: None if line.startswith("P2:") else line)}, "lacks a 3x4 P2"),
    "calib_bad_number": ({"--calib": lambda t: _calib(t, _p2("seven"))}, "cannot parse 'P2'"),
    "calib_empty": ({"--calib": lambda t: _text(t / "c.txt", "")}, "c.txt"),
    "camera_absent": ({"--camera": "7"}, "P7"),
    "no_calib_nor_intrinsics": ({"--calib": None}, "give --intrinsics"),
    "intrinsics_three_values": ({"--calib": None, "--intrinsics": "700,700,600"},
                                "expected fx,fy,cx,cy"),
    "intrinsics_words": ({"--calib": None, "--intrinsics": "a,b,c,d"}, "expected fx,fy,cx,cy"),
    "intrinsics_principal_point_outside": ({"--calib": None,
                                            "--intrinsics": "700,700,3000,180"},
                                           "principal point"),
    "intrinsics_principal_point_off_centre": ({"--calib": None,
                                               "--intrinsics": "700,700,1100,180"},
                                              "off centre"),
    # the outputs
    "out_is_a_file": ({"--out": lambda t: _text(t / "file", "x")}, "is not a folder"),
    "out_under_a_file": ({"--out": lambda t: os.path.join(_text(t / "file", "x"), "o")},
                         "cannot write there"),
    "out_in_proc": ({"--out": lambda t: "/proc/drs_vpt_out"}, "cannot write there"),
    # the weights and the mode
    "no_weights": ({}, "needs --checkpoint"),
    "checkpoint_missing": ({"--checkpoint": lambda t: str(t / "none")}, "none"),
    "params_missing": ({"--params": lambda t: str(t / "none")}, "none"),
    "learned_two_scans": ({"--scan": [SCAN, SCAN], "--image": [IMAGE, IMAGE]},
                          "registers one --scan"),
    "classical_pairs_mismatch": ({"--mode": "classical", "--scan": [SCAN, SCAN]},
                                 "pairs each --scan with one --image"),
    "classical_calib_count": ({"--mode": "classical", "--scan": [SCAN] * 3,
                               "--image": [IMAGE] * 3, "--calib": [CALIB] * 2},
                              "one for all frames or one per frame"),
    "classical_no_guess": ({"--mode": "classical", "--calib": None,
                            "--intrinsics": "721.5,721.5,609.6,172.9"}, "initial guess"),
    "init_pose_unreadable": ({"--mode": "classical",
                              "--init-pose": lambda t: _pose(t, "a b c d\n")}, "--init-pose"),
    "init_pose_not_finite": ({"--mode": "classical",
                              "--init-pose": lambda t: _pose(t, "nan 0 0 0\n" * 4)},
                             "finite 3x4 or 4x4"),
    "init_pose_behind": ({"--mode": "classical", "--init-pose": lambda t: _pose(
        t, "1 0 0 0\n0 -1 0 0\n0 0 -1 0\n0 0 0 1\n")}, "initial guess"),
    "classical_image_halved": ({"--mode": "classical", "--image": lambda t: _image(
        t, lambda i: i.resize((621, 188)))}, "621 x 188) and"),
    "source_unknown": ({"--mode": "classical", "--source": "nowhere"}, "unknown source kind"),
    "source_root_missing": ({"--mode": "classical", "--source": "kitti_object",
                             "--root": lambda t: str(t / "none")}, "none"),
    "source_frames_out_of_range": ({"--mode": "classical", "--source": "kitti_object",
                                    "--root": lambda t: os.path.dirname(REAL),
                                    "--frames": "0:99"}, "--frames"),
}


def _bytes(path, n):
  path.write_bytes(b"\0" * n)
  return path


def _argv(tmp_path, changes):
  args = {"--scan": SCAN, "--image": IMAGE, "--calib": CALIB, "--out": str(tmp_path / "out")}
  if changes.get("--mode") != "classical":
    args["--checkpoint" if "--params" not in changes else "--params"] = str(tmp_path / "ckpt")
  if not changes or "--checkpoint" in changes or "--params" in changes:
    args.pop("--checkpoint", None)
  for flag, value in changes.items():
    args[flag] = value(tmp_path) if callable(value) else value
  if "--source" in changes:
    for flag in ("--scan", "--image", "--calib"):
      args.pop(flag)
  argv = []
  for flag, value in args.items():
    for v in ([] if value is None else value if isinstance(value, list) else [value]):
      argv += [flag, v]
  return argv, args["--out"]


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_exits_2_names_it_and_writes_nothing(case, tmp_path, capsys, monkeypatch):
  changes, words = CASES[case]
  monkeypatch.setattr(register, "run_learned", lambda *a: pytest.fail("reached the model"))
  from drs_vpt_jax.calib import run
  monkeypatch.setattr(run, "run", lambda *a: pytest.fail("reached the solver"))
  if case in ("no_weights", "checkpoint_missing", "params_missing"):
    monkeypatch.undo()  # the runner itself refuses these, before it builds anything
  argv, out = _argv(tmp_path, changes)
  assert register.main(argv) == 2, argv
  err = capsys.readouterr().err
  assert err.startswith("error: ") and words in err, err
  assert "Traceback" not in err
  for name in PICTURES:
    assert not os.path.exists(os.path.join(out, name)), name


def test_the_table_covers_at_least_forty_cases():
  assert len(CASES) >= 40
