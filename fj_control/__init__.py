"""
Prescribed-performance backstepping control of a flexible joint (SONG et al. 2023).

The modules at this level are the pure numerical core: they import numpy/scipy at most and
never rclpy. ROS 2 lives in :mod:`fj_control.nodes` only.
"""

__version__ = '0.1.0'
