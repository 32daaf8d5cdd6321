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


class _Compiled:
    """A compiled handler: its address, and what keeps its code alive."""

    def __init__(self, address: int, keep):
        self.address = address
        self.keep = keep


def _llvm_handler(write: int, exit_: int, address: int, length: int) -> _Compiled:
    """``write(2, MESSAGE); _exit(130)`` as four lines of LLVM IR, compiled by llvmlite (which Numba
    brings). Numba's own ``cfunc`` took 0.5 s per process to build the same handler (its compiler
    pipeline starting up), a third of a whole ``relaxmpc solve``; this takes about 10 ms."""
    import llvmlite.binding as llvm

    llvm.initialize_native_target()
    llvm.initialize_native_asmprinter()
    ir = f"""
define void @handler(i32 %sig) {{
  %write = inttoptr i64 {write} to i64 (i32, i8*, i64)*
  %text = inttoptr i64 {address} to i8*
  %written = call i64 %write(i32 2, i8* %text, i64 {length})
  %exit = inttoptr i64 {exit_} to void (i32)*
  call void %exit(i32 130)
  ret void
}}
"""
    module = llvm.parse_assembly(ir)
    module.verify()
    machine = llvm.Target.from_default_triple().create_target_machine()
    engine = llvm.create_mcjit_compiler(module, machine)
    engine.finalize_object()
    return _Compiled(engine.get_function_address("handler"), (engine, module))


def _numba_handler(write, exit_, address: int, length: int) -> _Compiled:
    """The same handler through Numba's ``cfunc`` (slower to build; used where llvmlite fails)."""
    import numba

    @numba.cfunc("void(int32)")
    def handler(signum):  # pragma: no cover - runs in the signal context
        write(2, address, length)
        exit_(130)

    return _Compiled(handler.address, handler)


def _handler():
    """``(libc, compiled handler)``, built once per process; None where it cannot be built."""
    global _HANDLER
    if _HANDLER is not None or sys.platform == "win32":
        return _HANDLER or None
    try:
        libc = ctypes.CDLL(None)
        _exit, write = libc._exit, libc.write
        _exit.argtypes, _exit.restype = [ctypes.c_int], None
        write.argtypes, write.restype = [ctypes.c_int, ctypes.c_size_t, ctypes.c_size_t], ctypes.c_ssize_t
        address, length = ctypes.addressof(_BUFFER), len(MESSAGE)
        try:
            compiled = _llvm_handler(ctypes.cast(write, ctypes.c_void_p).value,
                                     ctypes.cast(_exit, ctypes.c_void_p).value, address, length)
        except Exception:  # noqa: BLE001 - an llvmlite without MCJIT: Numba's cfunc instead
            compiled = _numba_handler(write, _exit, address, length)
        libc.signal.restype = ctypes.c_void_p
        libc.signal.argtypes = [ctypes.c_int, ctypes.c_void_p]
        _HANDLER = (libc, compiled)
    except Exception:  # no libc, llvmlite or Numba: Python's handler stays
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
