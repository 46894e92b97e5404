"""semcond core library: semantically conditioned local features for visual localization.

No ROS imports anywhere in this package (the ROS side lives in ``semcond_ros``).
"""
__version__ = "0.1.0"
