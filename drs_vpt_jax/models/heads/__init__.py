"""Output heads of DRS-VPT: image DPT, per-view pose, scale, scan, feature pyramids."""
