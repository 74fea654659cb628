"""Reconstruction of one task with the rig's known poses (`reconstruct.reconstruct_task`): configuration and
record, the sparse and stereo stages, the visual hull, the cached static background, the held-out-camera
score it records, the rig's geometry (which method fits it) and calibration, and resuming a run's tasks."""
