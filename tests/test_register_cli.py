"""The register CLI end to end on the real KITTI frames, and its handling of bad input."""

import json
import os

import numpy as np
import pytest
from PIL import Image

from drs_vpt_jax import register
from conftest import needs_realdata, realdata  # noqa: E402

REAL = realdata("kitti_object", "training")
pytestmark = needs_realdata("kitti_object")  # every test but one reads its frames
FRAME = {"scan": os.path.join(REAL, "velodyne", "000001.bin"),
         "image": os.path.join(REAL, "image_2", "000001.png"),
         "calib": os.path.join(REAL, "calib", "000001.txt")}
# The classical mode's refinement tests: 000002 (a street with many contours) refines in every
# benchmark trial; 000001 (a highway, contours converging on the vanishing point) in 80 %
# (benchmarks/RESULTS.md), its seed-3 start among the misses.
STREET = {k: v.replace("000001", "000002") for k, v in FRAME.items()}
PICTURES = ("overlay.png", "similarity.png", "features.png", "confidence.png")


def _args(out, **kw):
  kw = FRAME | kw
  argv = ["--out", str(out)]
  for k, v in kw.items():
    if v is not None:
      argv.append(f"--{k.replace('_', '-')}={v}")
  return argv


def _check_outputs(out):
  record = json.load(open(os.path.join(out, "pose.json")))
  T = np.asarray(record["T_cam0_scan"])
  assert T.shape == (4, 4) and np.all(np.isfinite(T))
  np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4)
  assert set(record["errors"]) >= {"init", "level_0", "level_2"}
  for name in PICTURES:
    picture = np.asarray(Image.open(os.path.join(out, name)))
    assert picture.ndim == 3 and picture.shape[1] >= 640
    assert picture.std() > 5.0, f"{name} is blank"
  return record


def test_learned_mode_on_kitti(tmp_path, tiny_checkpoint, capsys):
  """As a user reads it: the files, the warning about a synthetic-only checkpoint, the verdict
  on the terminal and the exit status that follows it."""
  code = register.main(_args(tmp_path / "out", checkpoint=tiny_checkpoint))
  record = _check_outputs(tmp_path / "out")
  assert code == (3 if record["failed"] else 0)
  out, err = capsys.readouterr()
  printed = json.loads(out)
  assert printed["pose"].endswith("pose.json") and len(printed["pictures"]) == 4
  assert printed["failed"] == record["failed"]
  assert record["image_hw_solver"][1] == 70  # the checkpoint's long side
  assert "trained on synthetic scenes only" in err
  assert ("FAILED" if record["failed"] else "registered") in err
  assert "against the reference: start" in err


def _write_scan(path, points):
  np.save(path, np.asarray(points, np.float32))
  return str(path)


@pytest.mark.parametrize("case, message", [
    ("empty", "holds no points"),
    ("nan", "NaN or infinite"),
    ("intrinsics", "focal lengths"),
    ("no_weights", "needs --checkpoint"),
    ("missing_checkpoint", "no checkpoints"),
    ("missing_image", "missing file"),
    ("out_is_a_file", "exists and is not a folder"),
    ("out_under_a_file", "cannot write there"),
    ("out_in_proc", "cannot write there"),
    ("calib_fx_zero", "P2: a projection matrix needs a finite K with fx, fy > 0"),
    ("calib_binary", "is not a text file of 'KEY: values' lines"),
    ("halved_image", "621 x 188) and"),
    ("halved_image_classical", "621 x 188) and"),
    ("cropped_image", "calibration is for another image size"),
])
def test_bad_input_exits_nonzero_and_writes_no_pose(tmp_path, tiny_checkpoint, capsys, case,
                                                    message, monkeypatch):
  kw = {"checkpoint": tiny_checkpoint}
  out = tmp_path / "out"
  if case.endswith("_image") or case == "halved_image_classical":  # the full-size P2
    image = Image.open(FRAME["image"])
    image = (image.resize((621, 188)) if case.startswith("halved")
             else image.crop((0, 0, 700, 375)))
    if case.endswith("classical"):
      kw = {"mode": "classical", "min_frames": 1}
    image.save(tmp_path / "small.png")
    kw["image"] = str(tmp_path / "small.png")
  if case == "calib_fx_zero":
    lines = open(FRAME["calib"]).read().splitlines()
    lines = [line.replace(line.split()[1], "0", 1) if line.startswith("P2:") else line
             for line in lines]
    (tmp_path / "calib.txt").write_text("\n".join(lines) + "\n")
    kw["calib"] = str(tmp_path / "calib.txt")
  elif case == "calib_binary":
    kw["calib"] = FRAME["image"]
  if case.startswith("out_"):  # refused before any work: the registration is never run
    monkeypatch.setattr(register, "run_learned", lambda *a: pytest.fail("ran the model"))
    (tmp_path / "file").write_text("x")
    out = {"out_is_a_file": tmp_path / "file", "out_under_a_file": tmp_path / "file" / "out",
           "out_in_proc": "/proc/drs_vpt_out"}[case]
  if case == "empty":
    kw["scan"] = _write_scan(tmp_path / "empty.npy", np.zeros((0, 3)))
  elif case == "nan":
    kw["scan"] = _write_scan(tmp_path / "nan.npy", np.full((100, 3), np.nan))
  elif case == "intrinsics":
    kw |= {"calib": None, "intrinsics": "-700,700,600,180"}
  elif case == "no_weights":
    kw["checkpoint"] = None
  elif case == "missing_checkpoint":
    kw["checkpoint"] = str(tmp_path / "nowhere")
  elif case == "missing_image":
    kw["image"] = str(tmp_path / "nowhere.png")
  assert register.main(_args(out, **kw)) == 2
  assert message in capsys.readouterr().err
  assert not os.path.exists(os.path.join(out, "pose.json"))


def test_non_finite_pose_is_never_written():
  from drs_vpt_jax import registration
  result = registration.Result(np.zeros((28, 70, 3), np.uint8), np.eye(3), np.zeros((4, 3)),
                               np.eye(4), np.full((4, 4), np.nan), np.tile(np.eye(4), (3, 1, 1)),
                               False, [], [], {})
  with pytest.raises(ValueError, match="not finite"):
    registration.pose_record(result, None)


def test_classical_mode_refines_one_frame_but_does_not_accept_it_by_default(tmp_path, capsys):
  """One frame is refined (its stages in T_levels), but by default a result needs three
  frames: rejected, the start written back, exit 3, and the user told what to do."""
  from drs_vpt_jax.calib import starts
  from drs_vpt_jax.data.readers.kitti import read_calibration
  _, T_true = read_calibration(STREET["calib"], 2)
  delta = starts.perturbation(np.random.default_rng(3))  # 1-2 deg, 10-20 cm
  np.savetxt(tmp_path / "guess.txt", delta @ T_true)
  out = tmp_path / "classical"
  assert register.main(_args(out, mode="classical", init_pose=tmp_path / "guess.txt",
                            **STREET)) == 3
  record = _check_outputs(out)
  errors = record["errors"]
  final = errors[f"level_{len(record['T_levels']) - 1}"]
  assert errors["init"]["rot_deg"] > 0.9 and final["rot_deg"] < errors["init"]["rot_deg"]
  assert record["verdict"]["status"] == "rejected"
  np.testing.assert_array_equal(np.asarray(record["T_cam0_scan"]), np.asarray(record["T_init"]))
  assert "1 distinct frame(s) cannot vouch for the result" in capsys.readouterr().err


def test_learned_pose_that_sees_no_point_exits_2(tmp_path, tiny_checkpoint, capsys, monkeypatch):
  from drs_vpt_jax.registrar import Registrar
  real = Registrar.register
  away = np.diag([1.0, -1.0, -1.0, 1.0]).astype(np.float32)  # 180 deg about x: the scan behind
  monkeypatch.setattr(Registrar, "register", lambda self, *a: real(self, *a)._replace(
      T_cam0_scan=away, T_levels=np.tile(away, (3, 1, 1))))
  assert register.main(_args(tmp_path / "out", checkpoint=tiny_checkpoint)) == 2
  assert "does not project into the image under the registered pose" in capsys.readouterr().err
  assert not os.path.exists(tmp_path / "out")


def test_failed_registration_exits_3_and_says_so(tmp_path, tiny_checkpoint, capsys, monkeypatch):
  from drs_vpt_jax.registrar import Registrar
  real = Registrar.register
  monkeypatch.setattr(Registrar, "register",
                      lambda self, *a: real(self, *a)._replace(failed=True))
  assert register.main(_args(tmp_path / "out", checkpoint=tiny_checkpoint)) == 3
  assert "FAILED" in capsys.readouterr().err
  assert json.load(open(tmp_path / "out" / "pose.json"))["failed"] is True


def test_classical_scan_behind_the_camera_exits_2_before_writing(tmp_path, capsys):
  from drs_vpt_jax.data.readers.kitti import read_calibration
  _, T_true = read_calibration(FRAME["calib"], 2)
  sweep = np.fromfile(FRAME["scan"], np.float32).reshape(-1, 4)[:, :3]
  ahead = sweep[sweep @ T_true[2, :3] + T_true[2, 3] > 1.0]  # the half the camera looks at
  np.savetxt(tmp_path / "behind.txt", np.diag([-1.0, 1.0, -1.0, 1.0]) @ T_true)  # 180 deg about y
  out = tmp_path / "classical"
  argv = _args(out, mode="classical", scan=_write_scan(tmp_path / "ahead.npy", ahead),
               init_pose=tmp_path / "behind.txt")
  assert register.main(argv) == 2
  assert "does not project into the image under the initial guess" in capsys.readouterr().err
  assert not os.path.exists(out)


def test_classical_scan_without_depth_edges_exits_2_before_writing(tmp_path, capsys):
  """A flat wall 10 m ahead fills the image but has no depth discontinuity."""
  from drs_vpt_jax.data.readers.kitti import read_calibration
  _, T_true = read_calibration(FRAME["calib"], 2)
  x, y = np.meshgrid(np.linspace(-12, 12, 200), np.linspace(-4, 4, 80))
  wall_cam = np.stack([x.ravel(), y.ravel(), np.full(x.size, 10.0)], 1)
  wall = (wall_cam - T_true[:3, 3]) @ T_true[:3, :3]  # into the scan frame
  out = tmp_path / "classical"
  argv = _args(out, mode="classical", scan=_write_scan(tmp_path / "wall.npy", wall))
  assert register.main(argv) == 2
  assert "depth-edge points in view" in capsys.readouterr().err
  assert not os.path.exists(out)


@pytest.mark.parametrize("value, message", [
    ("-721.5,700,600,180", "focal lengths"),  # parsed as a value, then refused by its meaning
    ("nan,700,600,inf", "not finite: view 0 fx=nan, view 0 cy=inf"),
])
def test_intrinsics_values_reach_their_check(tmp_path, tiny_checkpoint, capsys, value, message):
  argv = ["--scan", FRAME["scan"], "--image", FRAME["image"], "--intrinsics", value,
          "--checkpoint", tiny_checkpoint, "--out", str(tmp_path / "out")]
  assert register.main(argv) == 2
  assert message in capsys.readouterr().err
  assert not os.path.exists(tmp_path / "out" / "pose.json")


def test_classical_start_it_cannot_improve_is_returned_unchanged(tmp_path, capsys):
  """At the true calibration the chamfer cost cannot fall by the 5 % the self-check asks:
  rejected, the start written back unchanged, exit 3, the reason on the terminal."""
  from drs_vpt_jax.data.readers.kitti import read_calibration
  _, T_true = read_calibration(FRAME["calib"], 2)
  np.savetxt(tmp_path / "guess.txt", T_true)
  out = tmp_path / "classical"
  assert register.main(_args(out, mode="classical", init_pose=tmp_path / "guess.txt")) == 3
  record = json.load(open(out / "pose.json"))
  assert record["failed"] and record["verdict"]["status"] == "rejected"
  np.testing.assert_array_equal(np.asarray(record["T_cam0_scan"]), np.asarray(record["T_init"]))
  assert "FAILED, rejected: the cost did not fall" in capsys.readouterr().err


def test_classical_verdict_reports_what_one_frame_does_not_constrain(tmp_path):
  """Accepted from one frame (--min-frames 1): its edges leave directions unconstrained (here,
  measured: roll and t_z); they are named, and the result's move along them is taken back."""
  from drs_vpt_jax.calib import starts
  from drs_vpt_jax.data.readers.kitti import read_calibration
  _, T_true = read_calibration(STREET["calib"], 2)
  np.savetxt(tmp_path / "guess.txt", starts.perturbation(np.random.default_rng(3)) @ T_true)
  out = tmp_path / "classical"
  assert register.main(_args(out, mode="classical", init_pose=tmp_path / "guess.txt",
                            min_frames=1, **STREET)) == 0
  record = json.load(open(out / "pose.json"))
  v = record["verdict"]
  assert v["status"] == "unconstrained" and v["unconstrained"]
  assert "one frame is weak evidence" in v["reason"]  # the user is told to give more frames
  assert v["cost_result"] < v["cost_start"] and set(v["sigma"]) == {
      "t_x", "t_y", "t_z", "r_x", "r_y", "r_z"}
  # Measured: 1.48 deg / 0.109 m -> 0.30 deg / 0.046 m.
  assert record["errors"]["result"]["rot_deg"] < record["errors"]["init"]["rot_deg"]


MORE = os.path.join(os.path.dirname(REAL), "..", "kitti_object_more")


def test_classical_calibrates_the_frames_of_a_rig_together(tmp_path):
  """The three kitti_object_more frames share one calibration: from one perturbed guess they
  are solved together (--source), one correction for all, each frame's errors and overlay."""
  from drs_vpt_jax.calib import starts
  from drs_vpt_jax.data.readers.kitti import read_calibration
  _, T_true = read_calibration(os.path.join(MORE, "training", "calib", "000003.txt"), 2)
  np.savetxt(tmp_path / "guess.txt", starts.perturbation(np.random.default_rng(3)) @ T_true)
  out = tmp_path / "rig"
  code = register.main(["--mode", "classical", "--source", "kitti_object", "--root", MORE,
                        "--init-pose", str(tmp_path / "guess.txt"), "--out", str(out)])
  record = json.load(open(out / "pose.json"))
  # Measured: see benchmarks/RESULTS.md (three frames together), exit 0.
  assert code == 0 and record["verdict"]["status"] != "rejected"
  assert "weak evidence" not in record["verdict"]["reason"]
  assert record["verdict"]["frames_used"] == [True] * 3 and len(record["frames"]) == 3
  poses = [np.asarray(f["T_cam0_scan"]) for f in record["frames"]]
  for f, T in zip(record["frames"], poses):
    np.testing.assert_allclose(T, poses[0], atol=1e-9)  # one calibration, one result
    assert f["errors"]["result"]["rot_deg"] < 0.5 * f["errors"]["init"]["rot_deg"]
  for k in range(3):
    assert np.asarray(Image.open(out / f"overlay_frame_{k}.png")).std() > 5.0


@pytest.mark.parametrize("argv, message", [
    (["--scan", FRAME["scan"], "--scan", FRAME["scan"], "--image", FRAME["image"]],
     "pairs each --scan with one --image"),
    (["--source", "kitti_object", "--root", MORE, "--frames", "0,7"], "has 3 items"),
    (["--source", "kitti_object", "--root", MORE, "--frames", "a:b"], "--frames: expected"),
    (["--scan", FRAME["scan"], "--image", FRAME["image"], "--min-frames", "0"],
     "--min-frames) must be at least 1, got 0"),
    (["--scan", FRAME["scan"], "--image", FRAME["image"], "--start-translation-error", "nan"],
     "--start-translation-error) must be a distance >= 0 in metres, got nan"),
])
def test_classical_frames_that_do_not_fit_exit_2(tmp_path, capsys, argv, message):
  argv = ["--mode", "classical", "--calib", FRAME["calib"], "--out", str(tmp_path / "out"), *argv]
  assert register.main(argv) == 2
  assert message in capsys.readouterr().err
  assert not os.path.exists(tmp_path / "out")
