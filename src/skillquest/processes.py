"""Helper processes that must not outlive the process that started them.

A leaf module: it imports nothing of ours.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal


def die_with_parent() -> None:
    """In a child process: get SIGKILL when the parent dies (Linux's PR_SET_PDEATHSIG), so a
    killed command leaves no orphan workers behind. Elsewhere a no-op."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the child finishes its work
        return
    if os.getppid() == 1:  # the parent died before prctl took effect
        os._exit(1)
