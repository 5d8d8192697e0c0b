"""Options for CasADi's JIT compilation, with its files kept out of the working directory.

CasADi's ``shell`` compiler (the system's C compiler) writes each function's C source,
object file and library into the current working directory and removes them when the
function is unloaded.  A planner keeps its compiled functions for the life of its
process, so the files would sit in the user's directory all that time and stay there
when the process is killed; and in a directory it may not write, compiling fails and
the functions are interpreted instead (several times slower).  Here they go into one
directory of this user's under the system's temporary directory.
"""

from __future__ import annotations

import os
import stat
import tempfile
import threading
from typing import Any

_LOCK = threading.Lock()
_DIRECTORY: str | None = None


def jit_directory() -> str:
    """The directory for this process's JIT files: ``seqlap-jit-<uid>`` in the
    system's temporary directory (mode 0700, reused by later processes; the file
    names carry random suffixes), or a new private one where that path is not a
    directory of this user's that only this user may write.

    Raises:
        RuntimeError: no temporary directory can be created (the callers then
            interpret the functions instead of compiling them).
    """
    global _DIRECTORY
    with _LOCK:
        if _DIRECTORY is not None and os.path.isdir(_DIRECTORY):
            return _DIRECTORY
        path = _shared_directory()
        if path is None:
            try:
                path = tempfile.mkdtemp(prefix="seqlap-jit-")
            except OSError as exc:
                raise RuntimeError(f"no temporary directory for compiled functions: {exc}") from exc
        _DIRECTORY = path
        return path


def _shared_directory() -> str | None:
    """``seqlap-jit-<uid>`` in the temporary directory, made if need be, or None
    where it cannot be made or is not a directory of this user's that only this
    user may write (or the system has no user ids)."""
    if not hasattr(os, "getuid"):
        return None
    path = os.path.join(tempfile.gettempdir(), f"seqlap-jit-{os.getuid()}")
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        info = os.lstat(path)
    except OSError:
        return None
    if (
        not stat.S_ISDIR(info.st_mode)
        or info.st_uid != os.getuid()
        or info.st_mode & (stat.S_IWGRP | stat.S_IWOTH)
    ):
        return None
    return path


def jit_options() -> dict[str, Any]:
    """CasADi ``Function`` options that JIT-compile it with the ``shell`` compiler
    at -O1, its files in :func:`jit_directory`.  Raises RuntimeError as that does."""
    return {
        "jit": True,
        "compiler": "shell",
        "jit_options": {"flags": ["-O1"], "verbose": False, "directory": jit_directory() + os.sep},
        "jit_temp_suffix": True,
    }
