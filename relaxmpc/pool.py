"""A local process pool that can be interrupted: Ctrl-C cancels the queue, keeps every finished
result and returns within seconds; workers die with their parent (even when it is SIGKILLed)."""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait


def _die_with_parent(parent: int) -> None:
    """Worker initializer: ignore Ctrl-C (the parent handles it) and exit when the parent goes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except OSError:  # pragma: no cover
            pass
    if os.getppid() != parent:  # the parent died before the line above
        os._exit(1)

    def watch():  # portable fallback: poll the parent
        import time

        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def run_parallel(function: Callable, items: Iterable, workers: int, on_result: Callable[[int, object], None]) -> None:
    """Call ``function(item)`` for every item on ``workers`` processes, handing each result to
    ``on_result(index, result)`` as it arrives (in completion order).

    On KeyboardInterrupt the queued items are cancelled, the workers are terminated, the results
    already handed over stay handed over, and KeyboardInterrupt is raised again.
    """
    items = list(items)
    if workers <= 1 or len(items) <= 1:
        for index, item in enumerate(items):
            on_result(index, function(item))
        return
    context = multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_die_with_parent,
                               initargs=(os.getpid(),))
    try:
        futures = {pool.submit(function, item): index for index, item in enumerate(items)}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            for future in done:
                on_result(futures[future], future.result())
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        for child in multiprocessing.active_children():
            child.terminate()
        raise
    else:
        pool.shutdown(wait=True)
