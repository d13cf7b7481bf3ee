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


def open_capture(path: Path):
    """A reader for the capture at path (its format detected from its files)."""
    from spot_pipeline.errors import InputError

    fmt = detect_format(path)
    if fmt == "stray":
        from spot_pipeline.formats.stray import StrayCapture

        return StrayCapture(path)
    if fmt == "record3d":
        from spot_pipeline.formats.record3d import Record3DCapture

        return Record3DCapture(path)
    if fmt == "polycam":
        from spot_pipeline.formats.polycam import PolycamCapture

        return PolycamCapture(path)
    if fmt == "folder":
        from spot_pipeline.formats.folder import FolderCapture

        return FolderCapture(path)
    raise InputError(path, "not a capture of a known format (Stray, Record3D, Polycam or plain folder)")
