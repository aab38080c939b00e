"""A light timing hook: CPU seconds per named step, returned to the caller (never printed)."""

import time
from contextlib import contextmanager


class Steps:
    """CPU seconds of the process (time.process_time: user + system, every thread) per named
    step, summed over repeats; `seconds` is the dict {name: s} in the order steps first ran."""

    def __init__(self):
        self.seconds = {}

    @contextmanager
    def __call__(self, name):
        start = time.process_time()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.process_time() - start
