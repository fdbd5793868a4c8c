"""One-line messages for the operating-system errors a user can act on (both CLIs use them)."""

from __future__ import annotations

import errno

from collections.abc import Callable
from typing import Any, NoReturn

__all__ = ["os_error_message", "run_reporting"]


def run_reporting(fn: Callable[..., Any], expected: tuple[type[BaseException], ...], fail: Callable[[str], NoReturn],
                  *args: Any, **kwargs: Any) -> Any:
    """fn(*args, **kwargs), with an `expected` error or an OS error turned into fail(one line).

    The two command lines' guard: `fail` prints the message and exits (their own console and
    exit code), `expected` are the errors whose messages already name the file and the fix.
    """
    try:
        return fn(*args, **kwargs)
    except expected as exc:
        fail(str(exc))
    except OSError as exc:  # permission, read-only or full disk: one line naming the path and the fix
        fail(os_error_message(exc))


def os_error_message(exc: OSError) -> str:
    """'PATH: what happened; what to do' for a permission, read-only, full-disk or other OS error.

    Work finished before the error is kept by every stage (atomic writes, per-shape completion
    flags, checkpoints), so the advice is always to fix the cause and rerun.
    """
    path = exc.filename or "(unknown path)"
    if exc.filename2:
        path = f"{path} -> {exc.filename2}"
    code = exc.errno
    if isinstance(exc, PermissionError) or code in (errno.EACCES, errno.EPERM):
        what = "permission denied; make it readable/writable for you (chmod/chown) or choose another output folder"
    elif code == errno.EROFS:
        what = "the file system is read-only; choose an output folder on a writable disk"
    elif code in (errno.ENOSPC, errno.EDQUOT):
        what = "no space left on the device (or over quota); free some space or choose another output folder"
    elif isinstance(exc, FileNotFoundError):
        what = "no such file or folder"
    else:
        what = exc.strerror or str(exc)
    return f"{path}: {what}. Work finished before this is kept; rerun the same command to continue"
