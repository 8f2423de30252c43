"""A name in one of OpenIGTLink's 20-byte fields: the header's device name, STATUS's error name.

Both are fixed fields of 20 bytes of UTF-8 (igtl_header.h IGTL_HEADER_NAME_SIZE, igtl_status.h
IGTL_STATUS_ERROR_NAME_LENGTH). `DeviceName(name)` is a name that fits (ValueError otherwise);
`DeviceName.cut(name)` is the name a longer one goes out as -- its first 20 bytes, never half a
character, as the OpenIGTLink library sends it (so OpenIGTLinkIF and this package agree on the wire:
``FiducialToScannerFused`` goes out as ``FiducialToScannerFus``). A `DeviceName` is a `str`, so it
goes wherever a name went before.
"""
from __future__ import annotations

from typing import Self

MAX_NAME_BYTES = 20


class DeviceName(str):
    """A str of at most `MAX_NAME_BYTES` bytes in UTF-8; `wire` is those bytes."""

    __slots__ = ()

    def __new__(cls, name: str) -> Self:
        if len(name.encode("utf-8")) > MAX_NAME_BYTES:
            raise ValueError(f"name '{name}' is over {MAX_NAME_BYTES} bytes")
        return super().__new__(cls, name)

    @classmethod
    def cut(cls, name: str) -> Self:
        """`name`'s first 20 bytes of UTF-8, ending on a character boundary (a name that fits is
        kept as it is)."""
        encoded = name.encode("utf-8")[:MAX_NAME_BYTES]
        # a multi-byte character cut in half is incomplete at the end only: drop that tail
        return cls(encoded.decode("utf-8", errors="ignore"))

    @property
    def wire(self) -> bytes:
        """The UTF-8 bytes the field carries (without its NUL padding)."""
        return self.encode("utf-8")
