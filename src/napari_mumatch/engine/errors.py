"""Error types of the engine.

Every problem the user can fix (a bad file, a bad parameter, an object too small)
is raised as :class:`MumatchError` with a one-line message that says what is wrong
and what to do. The CLI prints that line and exits with status 2; the napari layer
shows it as a notification. Anything else escaping the engine is a bug.
"""

from __future__ import annotations


class MumatchError(Exception):
    """A problem with the user's input or settings, with a one-line explanation."""

    def __init__(self, message: str):
        # Keep messages to one line: the CLI and napari show them verbatim.
        super().__init__(" ".join(str(message).split()))


class MeshError(MumatchError):
    """A mesh file or array that cannot be used as it is."""


class VolumeError(MumatchError):
    """A label volume that cannot be groomed."""


class ConfigError(MumatchError):
    """A configuration file or value that is invalid."""


class CancelledError(MumatchError):
    """The user cancelled a long computation."""
