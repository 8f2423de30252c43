"""The memory bound the targets assert (docs/design.md §9, "Input limits"): the peak of the Python
allocations (tracemalloc) while one input is read, against what the input's format allows it,
`bytes_factor` x its bytes (inflated, when compressed) + `pixel_factor` x 8 bytes per pixel its
header declares + `MEMORY_SLACK_BYTES`. A declared size over the limit counts for nothing: such an
input must be refused before a buffer of that size exists. numpy's buffers are traced too."""
from __future__ import annotations

import tracemalloc
from dataclasses import dataclass

MEMORY_SLACK_BYTES = 256 * 1024


@dataclass(frozen=True)
class Bound:
    bytes_factor: float
    pixel_factor: float

    def bytes(self, input_bytes: int, declared_pixels: int) -> int:
        return int(self.bytes_factor * input_bytes + self.pixel_factor * 8 * declared_pixels) + MEMORY_SLACK_BYTES


class Peak:
    """`with Peak() as peak: ...` then `peak.bytes`: the most allocated at once inside the block,
    above what was allocated when it began."""

    def __enter__(self):
        if not tracemalloc.is_tracing():
            tracemalloc.start()
        tracemalloc.reset_peak()
        self._base = tracemalloc.get_traced_memory()[0]
        return self

    def __exit__(self, *exc):
        self.bytes = tracemalloc.get_traced_memory()[1] - self._base
        return False


def bounded(run, limit: int, what: str, again=None):
    """`run()`'s value, once the peak it allocated is checked against `limit` bytes. Over it, the
    same input is read once more (`again()`, by default `run()` again): the first input to take a
    path may import a module or fill a cache, a cost that is not the input's and does not repeat;
    an allocation that repeats is the input's own, and an AssertionError."""
    with Peak() as peak:
        value = run()
    if peak.bytes > limit:
        with Peak() as second:
            (again or run)()
        if second.bytes > limit:
            raise AssertionError(f"{what}: allocated {second.bytes} bytes (bound {limit}; {peak.bytes} the first time)")
    return value
