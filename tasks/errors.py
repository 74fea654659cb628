"""The project's own exceptions. Each carries the fields a user needs to find the problem."""

from __future__ import annotations

from edgerecon.models.errors import EdgereconError  # the base lives in models (the innermost room)


class SessionError(EdgereconError):
    """A capture session cannot be read or is inconsistent.

    The message names the file, camera and timestamp where they are known.
    """

    def __init__(
        self,
        message: str,
        *,
        file: object | None = None,
        camera: str | None = None,
        timestamp: int | None = None,
    ) -> None:
        self.file = None if file is None else str(file)
        self.camera = camera
        self.timestamp = timestamp
        where = []
        if self.file is not None:
            where.append(f"file={self.file}")
        if camera is not None:
            where.append(f"camera={camera}")
        if timestamp is not None:
            where.append(f"timestamp={timestamp}")
        self.reason = message
        super().__init__(f"{message} [{', '.join(where)}]" if where else message)


class CalibrationError(SessionError):
    """A calibration is malformed, non-finite, not orthonormal or does not match the videos."""


class OutputFolderError(EdgereconError):
    """A run's output folder is missing where it must exist, or cannot be written."""

    def __init__(self, path: object, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"output folder {self.path}: {reason}")


class ReconstructionFailed(EdgereconError):
    """A task could not be reconstructed. Failure is data: callers record it and go on."""

    def __init__(self, task_id: int, reason: str, **details: object) -> None:
        self.task_id = task_id
        self.reason = reason
        self.details = details
        extra = "".join(f", {k}={v}" for k, v in details.items())
        super().__init__(f"task {task_id}: {reason}{extra}")


class PersonModelError(EdgereconError):
    """The person-segmentation model cannot be installed or run: a wheel without it, a file whose sha256 is
    not the pinned one, a file OpenCV cannot load or whose output is not the expected shape."""

    def __init__(self, path: object, reason: str) -> None:
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{reason} [file={self.path}]")
