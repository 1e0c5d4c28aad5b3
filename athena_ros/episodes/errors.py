"""Errors of episode bags."""

from __future__ import annotations


class EpisodeError(RuntimeError):
    """An episode bag that cannot be written or read; the message names the file."""
