"""The mistakes a user can fix: the exceptions ``mtf-grasp`` reports as one line, with exit status 2.

Every layer raises these (the settings, the data readers, the model file, the commands); the
command line (:func:`mtf_grasp_app.commands.main`) prints ``mtf-grasp COMMAND: MESSAGE`` for them
and a traceback only for anything else, a bug, or with ``mtf-grasp --debug``. The message names the
key, flag or file and says what to do. Each also derives from ``ValueError``, so a caller that
catches ``ValueError`` (as library code written for plain Python does) catches these too.

This module imports nothing, so importing it loads nothing: the settings and the federation
layer read :class:`ConfigError` from here without loading the data layer.
"""

from __future__ import annotations

__all__ = ["ArgumentError", "ConfigError", "DataError", "UserError"]


class UserError(Exception):
    """A mistake the user can fix; the message names what is wrong and where."""


class ConfigError(UserError, ValueError):
    """A run-config key is unknown or has an invalid value, or names a file or folder that is not there."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"run config '{key}': {message}")
        self.key = key


class ArgumentError(UserError, ValueError):
    """A command-line argument a command cannot use: a flag's value, or a file given as an argument."""


class DataError(UserError, ValueError):
    """A dataset folder or file, or a model file, that holds no usable data; the message names the file."""
