"""YOPO: You Only Pose Once, a DINO-based detection transformer for category-level 9D pose.

Library first: ``yopo.data`` (datasets and the synthetic generator), ``yopo.model``
(DINO + pose head), ``yopo.train`` (matcher, losses, loop), ``yopo.evaluation``
(the NOCS protocols and tables); ``python -m yopo`` wraps them.
"""

__version__ = "0.1.0"
