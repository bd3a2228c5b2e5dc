"""Dataset readers: one module per dataset, their format helpers beside them.

A reader is a random-access source: `len(reader)` items, `reader[i]` a validated `Sample`
(data/sample.py: images, intrinsics, T_cam0_cami, the scan in its own frame, T_cam0_scan, names),
raising `BadSample` (naming the file and the problem) for an item it cannot read; a pipeline
configured to skip counts those. It is built from the keyword arguments of its config entry
(`data.sources.make_source({"kind": name, ...})`: add the class, or a wrapper, to
`sources.KINDS`), reads nothing heavy in `__init__` beyond its index (per-instance caches go
through `memo.Memo`, which loader workers do not inherit), and names a missing optional
package with `data.io.require`. Each reader's docstring gives its release layout and frames.

Three families, by what else they provide:
  - LiDAR-and-camera sequences (`base.Sequence`: kitti.KittiOdometry, nuscenes, argoverse2,
    pandaset, oxford_spires, grandtour): single-view items with `image_view(i)` (the image
    and K only), `scan(i)` (the scan, T_cam_scan and its camera's K and image size, no pixels),
    `group(i)` (a sequence and camera) and `world_pose(i)` (T_world_cam); N-view samples are
    `covisibility.CovisibleItems` of them, which read N images and one scan per sample and
    compute their covisibility from the scans alone;
  - posed-depth scenes (`depth_maps.PosedDepthScene`: sevenscenes, twelvescenes):
    `frames(split)`, `view(frame)` (depth, K, pose) and `sample(frames)` against a fused map;
    N-view samples are `covisibility.CovisibleSets`;
  - the rest build their N-view samples themselves (wai, megadepth, eth3d, wildrgbd,
    scannetpp, generic), and kitti.KittiObject / KittiRaw are single frames.
Format helpers: colmap (COLMAP models, through pycolmap), undistort (pinhole maps of distorted
cameras), memo (the per-instance cache).
"""
