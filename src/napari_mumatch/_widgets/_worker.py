"""Helpers shared by the widgets' thread workers (no Qt here)."""

from __future__ import annotations

from dataclasses import dataclass

from ..engine.errors import MumatchError


@dataclass
class Failed:
    """A MumatchError returned by a worker (superqt re-raises a returned Exception, so it is wrapped)."""

    error: MumatchError


def guarded(gen):
    """Run a worker generator; return a MumatchError wrapped in :class:`Failed` instead of raising it
    (napari would show a traceback; the widget shows the one-line message)."""
    try:
        return (yield from gen)
    except MumatchError as exc:
        return Failed(exc)
