"""Waiting for an event instead of sleeping and hoping it happened."""
import time

# Long enough for a two-core machine running another heavy job beside the suite; a condition that
# holds returns at once, so only a failing test waits this long.
WAIT_S = 30.0


def wait_for(predicate, timeout: float = WAIT_S, interval: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` seconds pass; returns its last verdict."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())
