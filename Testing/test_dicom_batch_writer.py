"""dicom.batch_writer: what is put is written in batches, in order; a full queue drops the oldest and
says so; a batch that cannot be written is counted, and the writer goes on; close writes the rest."""
import threading

from CHICTracking.Logic.dicom.batch_writer import BatchWriter, unchanged

WAIT_S = 30.0


def test_batches_in_order_and_the_oldest_dropped_when_full():
    first_write, release = threading.Event(), threading.Event()
    written, dropped = [], []

    def write(batch):
        written.append(list(batch))
        first_write.set()
        assert release.wait(WAIT_S)

    writer = BatchWriter("test-writer", "item(s)", write, unchanged, max_queued=3, on_drop=dropped.append)
    assert writer.put(0)
    assert first_write.wait(WAIT_S)   # the writer holds [0] and waits: what comes now queues
    for item in range(1, 6):
        assert writer.put(item)
    assert dropped == [1, 2] and writer.dropped == 2
    release.set()
    writer.close(WAIT_S)
    assert written == [[0], [3, 4, 5]] and writer.written == 4
    assert not writer.put(6) and writer.written == 4


def test_a_failed_batch_is_counted_and_the_writer_goes_on():
    calls, failed = [], threading.Event()

    def write(batch):
        calls.append(list(batch))
        if len(calls) == 1:
            failed.set()
            raise OSError("disk full")

    writer = BatchWriter("test-writer", "item(s)", write, lambda item: item * 10)
    writer.put(1)
    assert failed.wait(WAIT_S)
    writer.put(2)
    writer.put(3)
    writer.close(WAIT_S)
    assert calls[0] == [10] and sum(calls[1:], []) == [20, 30]
    assert writer.failed == 1 and writer.written == 2
