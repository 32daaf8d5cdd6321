"""Ctrl-C during a solve: a C-level SIGINT handler that ends the process at once with exit 130.

A compiled SCP loop (Numba) or a native solver (IPOPT, SCIP) does not return to Python while it
runs, so Python's own handler would only notice Ctrl-C when the solve ends (115 s into a large
solve) and then fail inside the compiled code. Single-solve commands (``relaxmpc solve``,
``relaxmpc simulate``) therefore hold :func:`hard_interrupt` while they work: Ctrl-C prints one line
and exits 130 within microseconds. Nothing is left half-written, because every file the toolkit
writes is written to a temporary name and renamed into place complete. Commands that manage their
own interruption (``sweep``, ``compare``, ``reproduce``: finished rows kept) do not use it.
"""

from __future__ import annotations

import contextlib
import ctypes
import signal
import sys

MESSAGE = b"relaxmpc: interrupted\n"
_BUFFER = ctypes.create_string_buffer(MESSAGE)
_HANDLER = None


def _handler():
    """The compiled handler (built once per process; None where it cannot be built)."""
    global _HANDLER
    if _HANDLER is not None or sys.platform == "win32":
        return _HANDLER or None
    try:
        import numba

        libc = ctypes.CDLL(None)
        _exit, write = libc._exit, libc.write
        _exit.argtypes, _exit.restype = [ctypes.c_int], None
        write.argtypes, write.restype = [ctypes.c_int, ctypes.c_size_t, ctypes.c_size_t], ctypes.c_ssize_t
        address, length = ctypes.addressof(_BUFFER), len(MESSAGE)

        @numba.cfunc("void(int32)")
        def handler(signum):  # pragma: no cover - runs in the signal context
            write(2, address, length)
            _exit(130)

        libc.signal.restype = ctypes.c_void_p
        libc.signal.argtypes = [ctypes.c_int, ctypes.c_void_p]
        _HANDLER = (libc, handler)
    except Exception:  # no libc or no Numba: Python's handler stays
        _HANDLER = False
    return _HANDLER or None


@contextlib.contextmanager
def hard_interrupt():
    """Within the block, Ctrl-C (SIGINT) exits the process with status 130 at once."""
    installed = _handler()
    if installed is None or signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield
        return
    libc, handler = installed
    previous = signal.getsignal(signal.SIGINT)
    libc.signal(signal.SIGINT, handler.address)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)
