"""Typed errors of dsmnet_ros.

Library code raises subclasses of :class:`DsmnetError` (a ``ValueError``) with a message that
names the offending field and value. Command-line entry points turn them into a one-line message
and a non-zero exit status; library code never prints or exits.
"""
from __future__ import annotations


class DsmnetError(ValueError):
    """Base class of every user-facing dsmnet_ros error."""


class ConfigError(DsmnetError):
    """A configuration value or parameter is invalid (the message names it)."""


class InputFileError(DsmnetError):
    """An input file or directory is missing, unreadable, corrupt or of the wrong kind."""


class OutputFileError(DsmnetError):
    """An output cannot be written as asked (it would replace something the tool did not write,
    the data to write is invalid, or the place is not writable); the message names the path."""
