"""The user-error base: what a command reports in one line instead of a traceback.

Every exception that means "the input, the config or the files are not as they must be" (not a
bug of mvdepth) derives from :class:`UserError`, whatever else it derives from (``ValueError``
for bad values, ``RuntimeError`` for states): :func:`mvdepth.utils.cli.one_line_errors` turns it
into ``<command>: <message>`` and exit status 2. This module imports nothing, so every layer may
use it.
"""

from __future__ import annotations


class UserError(Exception):
    """A problem with what the user gave (an argument, a config key, a file): its message names
    the argument, key or file and says what to do."""


class ConfigError(UserError, ValueError):
    """A config value or override that cannot be trained or run; the message names the key."""
