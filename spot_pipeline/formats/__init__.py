"""Capture formats: detection by signature files; one reader module per format."""

from __future__ import annotations

from pathlib import Path

FORMATS = ("stray", "record3d", "polycam", "folder")


def detect_format(path: Path) -> str | None:
    """The capture format of a file or folder, or None when it is not a capture."""
    path = Path(path)
    if path.is_file():
        return "record3d" if path.suffix.lower() == ".r3d" else None
    if not path.is_dir():
        return None
    if (path / "rgb.mp4").is_file() and (
        (path / "odometry.csv").is_file() or (path / "camera_matrix.csv").is_file()
    ):
        return "stray"
    if (path / "keyframes").is_dir():
        return "polycam"
    if (path / "rgb").is_dir() and (path / "intrinsics.json").is_file():
        return "folder"
    return None
