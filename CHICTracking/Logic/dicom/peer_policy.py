"""Which DICOM peers may associate with the Storage SCP: hosts, calling and called AE titles.

A host not on ``--allow-host`` never gets as far as an association: its connection is closed as it
is accepted (``admission``). An association request from an allowed host is rejected with an
A-ASSOCIATE-RJ (DICOM PS3.8 §9.3.4, Table 9-21), result 1 *rejected-permanent*, source 1 *DICOM UL
service-user*, when its calling AE title is not on ``--allow-aet`` (reason 3
*calling-AE-title-not-recognized*) or the AE title it calls is not ours (reason 7
*called-AE-title-not-recognized*; ``any_called_aet``: take any). No data set is received before the
rejection, so nothing is stored or tracked.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..igtl.access import LOOPBACK, PeerSet

REJECTED_PERMANENT = 0x01
SOURCE_SERVICE_USER = 0x01
CALLING_AE_NOT_RECOGNIZED = 0x03
CALLED_AE_NOT_RECOGNIZED = 0x07


@dataclass(frozen=True)
class Rejection:
    """An A-ASSOCIATE-RJ: its ``result``, ``source`` and ``diagnostic`` codes and our ``reason``."""
    result: int
    source: int
    diagnostic: int
    reason: str


@dataclass(frozen=True)
class AssociationPolicy:
    """``aets``: calling AE titles accepted (None: any); ``hosts``: peer addresses (loopback by
    default, like every listener of CHICTracking); ``any_called_aet``: accept an association
    whatever AE title it calls (by default only ours)."""
    aets: tuple[str, ...] | None = None
    hosts: PeerSet = LOOPBACK
    any_called_aet: bool = False

    def check(self, calling_aet: str, called_aet: str, our_aet: str) -> Rejection | None:
        """None when an association calling ``called_aet`` from ``calling_aet`` may go on (its
        host was admitted at accept), else the rejection to send."""
        if self.aets is not None and calling_aet.strip() not in self.aets:
            return Rejection(REJECTED_PERMANENT, SOURCE_SERVICE_USER, CALLING_AE_NOT_RECOGNIZED,
                             f"calling AE title {calling_aet.strip()!r} not in --allow-aet")
        if not self.any_called_aet and called_aet.strip() != our_aet.strip():
            return Rejection(REJECTED_PERMANENT, SOURCE_SERVICE_USER, CALLED_AE_NOT_RECOGNIZED,
                             f"called AE title {called_aet.strip()!r} is not ours ({our_aet.strip()}; "
                             "--accept-any-called-aet takes any)")
        return None
