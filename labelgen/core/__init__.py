"""Numpy-only helpers shared by labelgen and the trainer: SE(3), geometry, IMU integration, sequence
selection and the config-tree machinery. Nothing here imports open3d, torch or a reader."""
