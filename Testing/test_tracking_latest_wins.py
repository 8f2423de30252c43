"""The one latest-wins slot (CHICTracking.Logic.tracking.latest_wins.LatestWinsMailbox)."""
import threading

import pytest

from CHICTracking.Logic.tracking.latest_wins import LatestWinsMailbox


def test_put_replaces_what_waits_and_hands_it_back():
    box: LatestWinsMailbox[int] = LatestWinsMailbox()
    assert box.put(1) is None
    assert box.put(2) == 1                      # 1 was never taken: the caller answers it SKIPPED
    assert box.take() == 2 and box.take_nowait() is None
    with pytest.raises(ValueError):
        box.put(None)


def test_take_waits_for_an_item_and_close_ends_it():
    box: LatestWinsMailbox[str] = LatestWinsMailbox()
    taken: list = []
    taker = threading.Thread(target=lambda: taken.extend([box.take(), box.take()]))
    taker.start()
    box.put("slice")
    box.close()                                 # whether "slice" was taken first or dropped, take() ends
    taker.join(timeout=10)
    assert not taker.is_alive()
    assert taken in (["slice", None], [None, None])
    assert box.take() is None
