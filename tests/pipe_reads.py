"""Loads that must not read a pipe nobody writes to: reading it would hang the test, not
fail it. The load runs in a thread; were the pipe read, each read is ended by opening the
pipe for writing, and the test fails."""

from __future__ import annotations

import os
import threading
import time

import pytest


def load_beside(pipe: os.PathLike, load, timeout: float = 30.0):
    """What ``load()`` returned, or the exception it raised; fails the test if it read ``pipe``."""
    outcome = []

    def run():
        try:
            outcome.append(load())
        except Exception as e:  # noqa: BLE001 - the caller asserts which
            outcome.append(e)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        deadline = time.monotonic() + timeout
        while thread.is_alive() and time.monotonic() < deadline:  # (it may read the pipe more than once)
            try:
                os.close(os.open(pipe, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:  # no reader at this instant
                pass
            thread.join(0.05)
        pytest.fail(f"the load read the pipe {pipe}")
    return outcome[0]
