"""The module's scene logic driven as its Qt timer would drive it."""
import time

from .waiting import WAIT_S


def pump(logic, condition, timeout_s=WAIT_S) -> bool:
    """Run the module's periodic work (what its Qt timer does) until `condition()` holds (True),
    or `timeout_s` s pass (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        logic.processEvents()
        logic.waitForTracking(timeout_s)
        if condition():
            return True
        time.sleep(0.01)
    return False
