"""Geometry: SE(3) transforms, spherical projection onto range images, rotated BEV boxes and their IoU, and the
paper's trajectory parameterisation (regression outputs <-> box trajectories)."""

from lfplatform.geometry.iou import bev_iou, bev_iou_aligned

__all__ = ["bev_iou", "bev_iou_aligned"]
