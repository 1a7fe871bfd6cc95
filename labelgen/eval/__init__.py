"""Odometry evaluation, numpy only: the KITTI devkit metric (kitti_devkit), evo-style APE/RPE (evo) and
KITTI/TUM pose files (trajectory_io)."""
