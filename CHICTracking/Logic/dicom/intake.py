"""Accept or refuse one received DICOM instance: validate, store the file, commit its rows.

Shared by the Storage SCP (``server``) and the folder watcher (``folder_watcher``), so both
inputs apply the same rules and answer with the same DICOM status codes (PS3.4 B.2.3 / PS3.7 C):

==========  =====================================================================================
``0x0000``  stored: file fsync'ed and renamed into place, its ``images`` rows committed (WAL,
            synchronous=FULL).  An identical resend of an instance already stored is also 0x0000
            (a scanner retrying after a lost association must not see a failure); nothing is added.
``0x0122``  SOP class not supported: not an MR image (MR, Enhanced MR, Legacy Converted Enhanced MR).
``0xA900``  data set does not match the SOP class: no SOP Instance UID, no pixel data, no usable
            geometry (``core.dicom_io.slices_from_dataset`` refused it), SOP class differing from the
            one negotiated.
``0xC000``  cannot understand: the data set does not parse, or its pixel data cannot be decoded
            (e.g. a compressed transfer syntax with no decoder installed, corrupt fragments).
``0x0111``  duplicate SOP instance: this SOP Instance UID was stored before with different content.
``0xA700``  out of resources: the file or the database row could not be written, or the instance
            is over the input limits (docs/design.md §9): more than ``MAX_IMAGE_FILE_BYTES`` (inflated,
            if deflated) or a header declaring more than ``MAX_IMAGE_PIXELS``, refused before its
            data set is inflated or its pixel data decoded; or the memory budget had no room for
            it (``memory_budget``) within ``memory_wait_s``, before its pixel data were read.
==========  =====================================================================================

Every refusal is logged and recorded in the ``refusals`` table with its reason; the caller (the
SCP handler) never raises, so the server keeps serving.

Geometry of each frame comes from ``core.dicom_io.slices_from_dataset`` (docs/design.md §1: ``ijk_to_ras`` in mm,
scanner RAS).  Files are stored as ``<store>/<SeriesInstanceUID>/<SOPInstanceUID>.dcm`` exactly as
received (DICOM Part 10: preamble, file meta, data set in the negotiated transfer syntax); UIDs are
checked against the DICOM UID grammar before they become path components.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import logging
import os
import re
import sqlite3
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import pydicom
from pydicom.dataset import Dataset
from pydicom.uid import UID, EnhancedMRImageStorage, LegacyConvertedEnhancedMRImageStorage, MRImageStorage

from ..core.dicom_io import (
    check_dicom_inflation,
    declared_dicom_pixels,
    frame_dtype,
    parse_elements,
    pixel_decode_failure,
    series_info,
    slices_from_dataset,
)
from ..core.errors import CHICTrackingError, ImageError, one_line
from ..core.images import SliceImage
from ..core.limits import MAX_IMAGE_PIXELS, check_declared_pixels, check_file_size
from .database import FrameRecord, Instant, TrackingDB, utc_now
from .memory_budget import DEFAULT_BUDGET_BYTES, MIB, MemoryBudget, Reservation

log = logging.getLogger(__name__)

ACCEPTED_SOP_CLASSES = (MRImageStorage, EnhancedMRImageStorage, LegacyConvertedEnhancedMRImageStorage)

class StoreStatus(IntEnum):
    """The C-STORE statuses the intake answers with (the table above)."""
    SUCCESS = 0x0000
    DUPLICATE_SOP_INSTANCE = 0x0111
    SOP_CLASS_NOT_SUPPORTED = 0x0122
    OUT_OF_RESOURCES = 0xA700
    DATASET_DOES_NOT_MATCH = 0xA900
    CANNOT_UNDERSTAND = 0xC000

    @property
    def hex(self) -> str:
        """As DICOM writes it: ``0xA900``."""
        return f"0x{self.value:04X}"

    @property
    def phrase(self) -> str:
        """Its name in DICOM PS3.4 B.2.3 / PS3.7 C (``history --refusals``, the supervision page)."""
        return _PHRASES[self]


_PHRASES = {StoreStatus.SUCCESS: "success", StoreStatus.SOP_CLASS_NOT_SUPPORTED: "SOP class not supported",
            StoreStatus.DATASET_DOES_NOT_MATCH: "data set does not match SOP class",
            StoreStatus.CANNOT_UNDERSTAND: "cannot understand",
            StoreStatus.DUPLICATE_SOP_INSTANCE: "duplicate SOP instance",
            StoreStatus.OUT_OF_RESOURCES: "out of resources"}


def status_phrase(code: int) -> str:
    """The name of a stored C-STORE status (``refusals.status``), "failure" for one this program
    does not send."""
    try:
        return StoreStatus(code).phrase
    except ValueError:
        return "failure"

_UID_RE = re.compile(r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*$")


def is_valid_uid(uid) -> bool:
    """True for a DICOM UID (PS3.5 §9: digits and dots, no leading zeros, at most 64 chars)."""
    return isinstance(uid, str) and 0 < len(uid) <= 64 and bool(_UID_RE.match(uid))


ERROR_COMMENT_MAX = 64   # ErrorComment is an LO: 64 characters at most


def error_comment(reason: str) -> str:
    """A failure's ``reason`` as the C-STORE ErrorComment: itself when it fits in 64 characters,
    else its first clause that does (a short, complete phrase; the whole reason goes to the log
    and the ``refusals`` table)."""
    if len(reason) <= ERROR_COMMENT_MAX:
        return reason
    for cut in (": ", " (", "; ", ", "):
        head = reason.split(cut, 1)[0]
        if len(head) <= ERROR_COMMENT_MAX:
            return head
    return reason[:ERROR_COMMENT_MAX - 4].rsplit(" ", 1)[0] + " ..."


@dataclass
class IntakeOutcome:
    """The answer to one instance: ``status`` (DICOM status), a one-line ``reason`` for failures
    and its short form for the C-STORE ``comment`` (``error_comment``: 64 characters at most),
    the ``image_ids`` of the rows committed (empty for refusals and identical resends), the frames
    as ``SliceImage`` (so the tracker need not read the file back) and the acquisition time
    (Unix seconds, None if the data set has none); ``reservation`` holds the frames' bytes in the
    memory budget until the tracker is done with them."""
    status: StoreStatus
    reason: str = ""
    comment: str = ""
    image_ids: list[int] = field(default_factory=list)
    slices: list[SliceImage] = field(default_factory=list)
    acquired_unix: float | None = None
    duplicate: bool = False
    reservation: Reservation | None = None   # the frames' bytes in the memory budget (stored images)
    no_room: bool = False                    # refused for want of memory only: worth sending again

    @property
    def ok(self) -> bool:
        return self.status == StoreStatus.SUCCESS


@dataclass(frozen=True)
class IntakeRefusal:
    """A data set refused on receipt, as the ``refusals`` table keeps it: when (``received``, Unix
    seconds), from whom (``sender``: ``AET@host:port``, or the watched file), which instance
    (``sop_instance_uid``/``sop_class_uid``, None when the data set did not say), the C-STORE
    ``status`` answered and the whole ``reason``."""
    received: float
    sender: str
    sop_instance_uid: str | None
    sop_class_uid: str | None
    status: StoreStatus
    reason: str


REASON_MAX_CHARS = 300   # of a library's message in a refusal's reason (the log, the refusals table)


class _Refused(CHICTrackingError):
    """An image the intake answers with a failure ``status`` (its C-STORE code) and ``reason``;
    ``comment``: the ErrorComment, when the reason's first clause is not the phrase to send."""

    def __init__(self, status: StoreStatus, reason: str, comment: str | None = None, no_room: bool = False):
        super().__init__(reason)
        self.status = status
        self.reason = reason
        self.comment = comment or error_comment(reason)
        self.no_room = no_room


def _image_refusal(exc: ImageError, status: StoreStatus) -> _Refused:
    """The answer to a data set the image checks refused: 0xA700 for one over an input limit
    (``exc.limit``), else ``status``; the reason without the source (always "data set" here)."""
    if exc.limit is not None:
        return _Refused(StoreStatus.OUT_OF_RESOURCES, exc.reason, "over the input limits")
    return _Refused(status, exc.reason)


# What accepting one instance holds at once, at most (docs/design.md §9; the DICOM fuzz target
# asserts it on every input): its bytes twice (those handed over -- the SCP lets pynetdicom's go
# once it has them -- and pydicom's copy of the pixel data), a deflated data set twice more once
# inflated, and per declared pixel its decoded samples (the pixel array; a compressed syntax's
# decoder output and its work besides), the frame (`frame_dtype`) and a byte of finiteness check;
# and the data set's own objects.
RAW_COPIES, INFLATED_COPIES = 2, 2
SAMPLE_COPIES_NATIVE, SAMPLE_COPIES_COMPRESSED = 1, 3
INSTANCE_OVERHEAD_BYTES = 256 << 10
# elements longer than this (the pixel data) are read once the budget has room for them
_DEFERRED_BYTES = 1 << 16


def intake_cost(part10_bytes: int, inflated_bytes: int, ds: Dataset) -> int:
    """Bytes reserved for an instance of ``part10_bytes`` (its data set ``inflated_bytes`` once
    inflated, 0 if not deflated) whose header ``ds`` (pixel data not read yet) declares its
    pixels. A header whose numbers do not convert, or declare more than MAX_IMAGE_PIXELS, declares no
    pixel here: it is refused before a pixel is decoded. Never raises."""
    raw = RAW_COPIES * part10_bytes + INFLATED_COPIES * inflated_bytes + INSTANCE_OVERHEAD_BYTES
    try:
        pixels = declared_dicom_pixels(ds, "data set")
        sample = -(-int(ds.get("BitsAllocated") or 16) // 8)
    except Exception:  # pydicom raises many types here; such a header is refused before a pixel is read
        return raw
    if pixels > MAX_IMAGE_PIXELS or not 0 < sample <= 8:
        return raw
    try:
        frame = frame_dtype(ds, "data set").itemsize
    except Exception:  # refused once decoded (slices_from_dataset reads the same values): the larger frame
        frame = 8
    syntax = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
    native = isinstance(syntax, UID) and syntax.is_transfer_syntax and not syntax.is_compressed
    return raw + pixels * ((SAMPLE_COPIES_NATIVE if native else SAMPLE_COPIES_COMPRESSED) * sample + frame + 1)


def acquisition_datetime(ds: Dataset) -> _dt.datetime | None:
    """When the image was acquired, as an aware datetime (the scanner's local time zone is assumed
    to be this machine's unless the data set carries TimezoneOffsetFromUTC)."""
    text = None
    if "AcquisitionDateTime" in ds and ds.AcquisitionDateTime:
        text = str(ds.AcquisitionDateTime)
    elif "PerFrameFunctionalGroupsSequence" in ds:
        try:
            text = str(ds.PerFrameFunctionalGroupsSequence[0].FrameContentSequence[0]
                       .FrameAcquisitionDateTime)
        except (AttributeError, IndexError, KeyError):
            text = None
    if not text:
        for date_kw, time_kw in (("AcquisitionDate", "AcquisitionTime"), ("ContentDate", "ContentTime")):
            if ds.get(date_kw) and ds.get(time_kw):
                text = f"{ds.get(date_kw)}{ds.get(time_kw)}"
                break
    if not text:
        return None
    try:
        value = pydicom.valuerep.DT(text)
    except ValueError:
        return None
    if value.tzinfo is None:
        offset = ds.get("TimezoneOffsetFromUTC")
        if offset:
            try:
                value = pydicom.valuerep.DT(text + str(offset))
            except ValueError:
                pass
    if value.tzinfo is None:
        value = value.astimezone()  # naive → machine local time
    return value


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Intake:
    """Validates, stores and records instances for one session.  Thread-safe (one per server).

    ``on_stored(outcome)`` is called after a successful commit (the tracking worker's wake-up); it
    must not raise and must be quick, it runs before the C-STORE response goes out. It takes over
    ``outcome.reservation`` and releases it once the frames are no longer kept (``TrackingWorker``).
    ``on_refused(IntakeRefusal)`` (an attribute, None by default; as quick, on the same thread) is
    called after each refusal is recorded -- the supervision page lists them through it.

    ``budget`` (``memory_budget.MemoryBudget``; default: one of ``DEFAULT_BUDGET_BYTES`` of its own)
    bounds what the instances being taken hold at once: an instance waits up to ``memory_wait_s``
    seconds for room before its pixel data are read, then is refused (0xA700).
    """

    def __init__(self, db: TrackingDB, store_dir: str | Path, session_id: int,
                 on_stored: Callable[[IntakeOutcome], None] | None = None,
                 budget: MemoryBudget | None = None, memory_wait_s: float = 10.0):
        self.db = db
        self.budget = budget or MemoryBudget(DEFAULT_BUDGET_BYTES)
        self.memory_wait_s = memory_wait_s
        # Absolute, so the paths in the database still work from another working directory.
        self.store_dir = Path(store_dir).resolve()
        self.store_dir.mkdir(parents=True, exist_ok=True)
        self.session_id = session_id
        self.on_stored = on_stored
        self.on_refused = None
        self._remove_stale_partials()
        # Duplicate check, file write and commit of one UID must not interleave between
        # associations; decoding and validation run outside it.
        self._uid_lock = threading.Lock()

    def _remove_stale_partials(self, min_age_s: float = 60.0) -> None:
        # A crash between write and rename leaves a temporary file that was never acknowledged.
        now = time.time()
        for path in self.store_dir.glob("*/.incoming-*.part"):
            try:
                if now - path.stat().st_mtime > min_age_s:
                    path.unlink()
                    log.info("removed unacknowledged partial file %s", path)
            except OSError:
                pass

    def accept_part10(self, part10: bytes, *, sender: str, negotiated_sop_class: str | None = None,
                      received: Instant | None = None) -> IntakeOutcome:
        """Handle one instance given as DICOM Part 10 bytes (preamble + file meta + data set).

        ``received`` is when its last byte arrived (``database.utc_now()``; default: now).
        """
        received = received or utc_now()
        sop_uid = sop_class = None
        reservation = None
        try:
            try:
                check_file_size(len(part10), "data set")
                inflated = check_dicom_inflation(part10, "data set")
            except ImageError as exc:
                raise _image_refusal(exc, StoreStatus.CANNOT_UNDERSTAND) from exc
            try:
                dataset = pydicom.dcmread(io.BytesIO(part10), defer_size=_DEFERRED_BYTES)
            except Exception as exc:
                raise _Refused(StoreStatus.CANNOT_UNDERSTAND,
                               f"data set does not parse: {one_line(exc, REASON_MAX_CHARS)}") from exc
            reservation = self._reserve(intake_cost(len(part10), inflated, dataset))
            try:
                parse_elements(dataset, "data set")
            except Exception as exc:
                raise _Refused(StoreStatus.CANNOT_UNDERSTAND,
                               f"data set does not parse: {one_line(exc, REASON_MAX_CHARS)}") from exc
            sop_uid = _text(dataset.get("SOPInstanceUID"))
            sop_class = _text(dataset.get("SOPClassUID"))
            outcome = self._accept(part10, dataset, sop_uid, sop_class, sender, negotiated_sop_class,
                                   received)
            del dataset   # its pixel data and pixel array: only the frames stay reserved
        except _Refused as refusal:
            outcome = IntakeOutcome(refusal.status, refusal.reason, refusal.comment, no_room=refusal.no_room)
        except Exception as exc:  # anything unforeseen is a refusal, never a dead server
            log.exception("intake failed")
            outcome = IntakeOutcome(StoreStatus.CANNOT_UNDERSTAND,
                                    f"cannot process data set: {one_line(exc, REASON_MAX_CHARS)}",
                                    "cannot process the data set")
        if outcome.ok and not outcome.duplicate and self.on_stored is not None:
            assert reservation is not None   # reserved before the data set was parsed
            reservation.release(reservation.nbytes - sum(s.pixels.nbytes for s in outcome.slices))
            outcome.reservation = reservation
            self.on_stored(outcome)
        elif reservation is not None:
            reservation.release()
        if outcome.ok:
            if outcome.duplicate:
                log.info("identical resend of %s from %s: already stored", sop_uid, sender)
        else:
            log.warning("refused %s (%s) from %s: %s %s", sop_uid, sop_class, sender,
                        outcome.status.hex, outcome.reason)
            record = IntakeRefusal(received.unix, sender, sop_uid, sop_class, outcome.status, outcome.reason)
            try:
                self.db.add_refusal(self.session_id, record)
            except sqlite3.Error:
                log.exception("could not record the refusal")
            if self.on_refused is not None:
                self.on_refused(record)
        return outcome

    def _reserve(self, nbytes: int) -> Reservation:
        reservation = self.budget.reserve(nbytes, self.memory_wait_s)
        if reservation is not None:
            return reservation
        limit = self.budget.limit_bytes
        if nbytes > limit:
            raise _Refused(StoreStatus.OUT_OF_RESOURCES, f"needs {nbytes / MIB:.4g} MiB to decode, over the whole "
                                                         f"--memory-budget-mb {limit / MIB:.4g}",
                           "over the memory budget")
        raise _Refused(StoreStatus.OUT_OF_RESOURCES,
                       f"no room in the --memory-budget-mb {limit / MIB:.4g} for its {nbytes / MIB:.4g} MiB after "
                       f"{self.memory_wait_s:g} s: send it again later",
                       "no memory for it now: send it again later", no_room=True)

    # ------------------------------------------------------------------------------------------
    def _accept(self, part10, ds, sop_uid, sop_class, sender, negotiated_sop_class,
                received) -> IntakeOutcome:
        if sop_class not in ACCEPTED_SOP_CLASSES:
            name = UID(sop_class).name if sop_class else "no SOP Class UID"
            raise _Refused(StoreStatus.SOP_CLASS_NOT_SUPPORTED, f"not an MR image: {name}")
        if negotiated_sop_class and negotiated_sop_class != sop_class:
            raise _Refused(StoreStatus.DATASET_DOES_NOT_MATCH,
                           f"SOP class {sop_class} differs from the negotiated {negotiated_sop_class}",
                           "SOP class differs from the negotiated one")
        if not is_valid_uid(sop_uid):
            raise _Refused(StoreStatus.DATASET_DOES_NOT_MATCH, f"invalid or missing SOP Instance UID {sop_uid!r}",
                           "invalid or missing SOP Instance UID")
        series_uid = _text(ds.get("SeriesInstanceUID"))
        if series_uid is not None and not is_valid_uid(series_uid):
            raise _Refused(StoreStatus.DATASET_DOES_NOT_MATCH, f"invalid Series Instance UID {series_uid!r}",
                           "invalid Series Instance UID")

        slices = self._frames(ds)
        series = series_info(ds)
        acquired = acquisition_datetime(ds)
        digest = hashlib.sha256(memoryview(part10)[_dataset_offset(part10):]).hexdigest()
        with self._uid_lock:
            stored = self.db.instance_digest(sop_uid)
            if stored is not None:
                if stored == digest:
                    return IntakeOutcome(StoreStatus.SUCCESS, image_ids=[], duplicate=True)
                raise _Refused(StoreStatus.DUPLICATE_SOP_INSTANCE,
                               f"SOP Instance UID {sop_uid} already stored with different content",
                               "SOP Instance UID already stored with different content")
            path = self._write_file(part10, series_uid or "no-series", sop_uid)
            try:
                ids = self.db.add_instance(
                    session_id=self.session_id, sop_instance_uid=sop_uid, sop_class_uid=sop_class,
                    series_instance_uid=series_uid, study_instance_uid=_text(ds.get("StudyInstanceUID")),
                    transfer_syntax_uid=_text(getattr(ds.file_meta, "TransferSyntaxUID", None)
                                              if hasattr(ds, "file_meta") else None),
                    sender=sender, received=received,
                    acquisition_time=acquired.isoformat() if acquired else None,
                    file_path=str(path), content_sha256=digest,
                    frames=[FrameRecord(k, s.pixels.shape[0], s.pixels.shape[1], s.ijk_to_ras)
                            for k, s in enumerate(slices)],
                    series_number=series.number, series_description=series.description)
            except sqlite3.Error as exc:
                # Not acknowledged, so the file must not look stored either.
                path.unlink(missing_ok=True)
                raise _Refused(StoreStatus.OUT_OF_RESOURCES,
                               f"database write failed: {one_line(exc, REASON_MAX_CHARS)}") from exc
        return IntakeOutcome(StoreStatus.SUCCESS, image_ids=ids, slices=slices,
                             acquired_unix=acquired.timestamp() if acquired else None)

    @staticmethod
    def _frames(ds: Dataset) -> list[SliceImage]:
        if "PixelData" not in ds and "FloatPixelData" not in ds and "DoubleFloatPixelData" not in ds:
            raise _Refused(StoreStatus.DATASET_DOES_NOT_MATCH, "no pixel data")
        try:   # before a byte is decoded: a small data set may declare a huge image
            check_declared_pixels(declared_dicom_pixels(ds, "data set"), "data set")
        except ImageError as exc:
            raise _image_refusal(exc, StoreStatus.DATASET_DOES_NOT_MATCH) from exc
        ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
        try:
            _ = ds.pixel_array  # decoded once here, cached by pydicom for slices_from_dataset
        except Exception as exc:
            short = f"cannot decode {UID(ts).name if ts else 'the pixel data'}"
            raise _Refused(StoreStatus.CANNOT_UNDERSTAND, pixel_decode_failure(ds, exc),
                           short if len(short) <= ERROR_COMMENT_MAX else "cannot decode the pixel data") from exc
        try:
            slices = slices_from_dataset(ds, "data set")
        except ImageError as exc:
            raise _image_refusal(exc, StoreStatus.DATASET_DOES_NOT_MATCH) from exc
        if not slices:
            raise _Refused(StoreStatus.DATASET_DOES_NOT_MATCH, "no frames")
        return slices

    def _write_file(self, part10: bytes, series_uid: str, sop_uid: str) -> Path:
        folder = self.store_dir / series_uid
        try:
            folder.mkdir(parents=True, exist_ok=True)
            final = folder / f"{sop_uid}.dcm"
            fd, tmp = tempfile.mkstemp(prefix=".incoming-", suffix=".part", dir=folder)
            try:
                with os.fdopen(fd, "wb") as fh:
                    fh.write(part10)
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, final)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
            # The rename itself must survive a crash before the row that points at it is committed.
            _fsync_dir(folder)
            return final
        except OSError as exc:
            raise _Refused(StoreStatus.OUT_OF_RESOURCES,
                           f"cannot store file: {one_line(exc, REASON_MAX_CHARS)}") from exc


def _dataset_offset(part10: bytes) -> int:
    """Byte offset of the data set in a Part 10 stream (after preamble and file meta group)."""
    if len(part10) < 144 or part10[128:132] != b"DICM":
        return 0
    # (0002,0000) UL, explicit VR little endian: tag(4) VR(2) length(2) value(4)
    group_length = int.from_bytes(part10[140:144], "little")
    return 144 + group_length


def _text(value) -> str | None:
    if value is None:
        return None
    text = str(value).strip()
    return text or None



