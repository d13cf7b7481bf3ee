"""spot-pipeline: RGB-D demonstrations to object-centric SE(3) trajectory data."""

import os

# Bad input is reported by the project in one line; FFmpeg's and OpenCV's own console logging
# would add lines of their own (set these variables yourself to see them).
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
os.environ.setdefault("OPENCV_LOG_LEVEL", "SILENT")
