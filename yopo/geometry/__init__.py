"""Geometry: rotations, camera projection, 2D boxes and 3D cuboids.

Frames: the OpenCV camera frame (x right, y down, z forward, metres) and the
NOCS canonical object frame (y up; bottle, bowl and can symmetric about y).
"""
