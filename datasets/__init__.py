"""Recordings: the data model, rosbag1/rosbag2/folder readers and writers, trajectory
files, the ground-truth survey, and the simulator. Imports only ``calibration``."""
