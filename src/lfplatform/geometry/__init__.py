"""Geometry: SE(3) transforms, spherical projection onto range images, rotated BEV boxes."""
