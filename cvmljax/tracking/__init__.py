"""Poses in every frame of a video, an image folder or a camera (`cvml track`).

Modules, imported one way: `video` (frame sources, the MP4 writer, a strip of frames) and
`mesh_overlay` (the mesh drawn at a pose with OpenCV, no GL); `smooth` (the one-euro filter on
SO(3) and the translation); `boxes` (where each frame's boxes come from: fixed, a detections
file, or following the previous pose, with the lost-track rule); `loop` (the loop and its
outputs: poses.csv, boxes.csv, track.mp4, summary.json); `sequence` (tracking a synthetic
sequence of data_prep.sequence and scoring it against its ground truth).
"""


class TrackError(ValueError):
    """Bad tracking input (a box outside the first frame, an unknown obj_id, a setting), in one line."""
