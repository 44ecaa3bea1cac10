"""How every ``mvdepth-*`` command ends on a user error: one line naming the argument, key or
file, exit status 2; the traceback only with ``MVDEPTH_DEBUG=1`` (or for real bugs)."""

from __future__ import annotations

import argparse
import errno
import functools
import os
import sys
from collections.abc import Callable
from typing import TypeVar

from mvdepth.errors import UserError

DEBUG_VARIABLE = "MVDEPTH_DEBUG"
"""Set to 1 to see the traceback of a user error as well (a bug report wants it)."""

USER_ERROR_STATUS = 2
"""The exit status of a user error (argparse's, for a bad argument, is 2 too)."""

_FILE_ERRNOS = {
    errno.ENOENT, errno.EACCES, errno.EPERM, errno.ENOSPC, errno.EROFS, errno.ENOTDIR,
    errno.EISDIR, errno.EEXIST, errno.EDQUOT, errno.ENAMETOOLONG, errno.ELOOP,
}  # fmt: skip
"""``OSError`` numbers that describe the user's files or disk, not a bug."""

F = TypeVar("F", bound=Callable)


def is_user_error(error: BaseException) -> bool:
    """A :class:`~mvdepth.errors.UserError`, or an ``OSError`` about the user's files or disk
    (missing, unreadable, read-only, full)."""
    if isinstance(error, UserError):
        return True
    # Raised with a message of their own (no errno): a missing or misplaced file.
    named = (
        FileNotFoundError,
        FileExistsError,
        PermissionError,
        IsADirectoryError,
        NotADirectoryError,
    )
    return isinstance(error, named) or (isinstance(error, OSError) and error.errno in _FILE_ERRNOS)


def one_line(error: BaseException) -> str:
    """The message of ``error`` as one line (an ``OSError`` with its file name)."""
    if isinstance(error, OSError) and error.strerror:
        where = error.filename
        text = error.strerror if where is None else f"{where}: {error.strerror}"
    else:
        text = str(error) or type(error).__name__
    return " ".join(text.split())


def one_line_errors(prog: str) -> Callable[[F], F]:
    """Decorate a command's ``main``: a user error (:func:`is_user_error`) ends it with
    ``<prog>: <message>`` on stderr and :data:`USER_ERROR_STATUS`; Ctrl-C with status 130 and
    no traceback. Anything else is a bug and keeps its traceback."""

    def decorate(main: F) -> F:
        @functools.wraps(main)
        def wrapped(*args, **kwargs):
            try:
                return main(*args, **kwargs)
            except KeyboardInterrupt:
                if os.environ.get(DEBUG_VARIABLE):
                    raise
                print(f"{prog}: interrupted", file=sys.stderr)
                raise SystemExit(130) from None
            except Exception as error:
                if not is_user_error(error) or os.environ.get(DEBUG_VARIABLE):
                    raise
                print(f"{prog}: {one_line(error)}", file=sys.stderr)
                raise SystemExit(USER_ERROR_STATUS) from None

        return wrapped  # type: ignore[return-value]

    return decorate


def bounded_int(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse ``type``: an integer in ``low``..``high`` (no upper bound if ``None``);
    argparse then names the option in its one-line error."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low or (high is not None and value > high):
            span = f"{low}-{high}" if high is not None else f"at least {low}"
            raise argparse.ArgumentTypeError(f"{value} is out of range ({span})")
        return value

    return parse
