"""BlazePose's heavy landmark model as a MediaPipe Tasks bundle, for ``physiopose run --model heavy``."""

from pathlib import Path

TASK = Path(__file__).resolve().parent / "pose_landmarker_heavy.task"
"""The bundle (physiopose checks it against its ``data/models/SHA256SUMS`` before use)."""
