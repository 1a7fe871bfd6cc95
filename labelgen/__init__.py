"""labelgen: stereo + IMU recordings -> DeepVIO supervision labels."""

__version__ = "0.1.0"
