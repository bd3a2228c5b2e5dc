"""Flax Linen modules of DRS-VPT."""
