"""Capture: what comes off the rig. Cameras and their calibration formats, frame sources (images, videos,
streams), the session manifest and the layouts it is found from, input validation, and live capture folders
(the gateway's contract, docs/live.md) with their replay."""
