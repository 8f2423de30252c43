"""Folder watcher: intake for scanners that export DICOM files instead of sending C-STOREs.

Polls a folder (recursively) every ``interval_s`` seconds.  A file is taken only once its size and
modification time have stayed the same for one whole poll (the scanner may still be writing it);
hidden files and ``*.part``/``*.tmp`` are skipped.  Each file goes through the same ``Intake`` as a
C-STORE (same validation, same stored copy, same statuses); a refusal is logged once per file
version, and a file that changes afterwards (an export that stalled longer than one poll and then
completed) is taken again; so is a file refused only because the memory budget had no room for
it.  The watched folder is never modified: files already handled are remembered by (path, size,
mtime), and after a restart a file seen again is an identical resend, which intake recognises by
its content digest and does not store twice.

Polling rather than inotify because exports often land on network shares where change
notifications do not arrive.
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path

from .intake import Intake, IntakeOutcome

log = logging.getLogger(__name__)

_SKIP_SUFFIXES = (".part", ".tmp", ".partial", ".crdownload")


class FolderWatcher:
    """Feeds every new, complete file under ``folder`` to ``intake``.

    ``on_outcome(path, outcome)`` is called for each file handled (tests, logging).
    """

    def __init__(self, folder: str | Path, intake: Intake, interval_s: float = 0.25,
                 on_outcome=None):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise NotADirectoryError(f"{self.folder}: not a folder")
        self.intake = intake
        self.interval_s = interval_s
        self.on_outcome = on_outcome
        self._done: dict[str, tuple[int, int]] = {}
        self._candidates: dict[str, tuple[int, int]] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="folder-watcher", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._thread.join(timeout)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll()
            except Exception:  # a vanished share must not end the watcher
                log.exception("polling %s failed", self.folder)
            self._stop.wait(self.interval_s)

    def poll(self) -> list[tuple[Path, IntakeOutcome]]:
        """One scan: hand over files that were stable since the previous scan."""
        seen: dict[str, tuple[int, int]] = {}
        for root, dirs, files in os.walk(self.folder):
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
            for name in sorted(files):
                if name.startswith(".") or name.lower().endswith(_SKIP_SUFFIXES):
                    continue
                path = os.path.join(root, name)
                try:
                    st = os.stat(path)
                except FileNotFoundError:
                    continue
                seen[path] = (st.st_size, st.st_mtime_ns)
        handled = []
        for path, signature in seen.items():
            if self._done.get(path) == signature:
                continue
            if self._candidates.get(path) != signature:
                continue  # new or still changing: look again next poll
            outcome = self._take(path)
            if outcome is not None:
                self._done[path] = signature
                handled.append((Path(path), outcome))
                if self.on_outcome is not None:
                    self.on_outcome(Path(path), outcome)
        self._candidates = seen
        for gone in set(self._done) - set(seen):
            del self._done[gone]
        return handled

    def _take(self, path: str) -> IntakeOutcome | None:
        try:
            with open(path, "rb") as fh:
                data = fh.read()
        except OSError as exc:
            log.warning("cannot read %s: %s", path, exc)
            return None
        outcome = self.intake.accept_part10(data, sender=f"watch:{path}")  # intake logs refusals
        # no room in the memory budget: taken again at the next poll, as a sender would resend it
        return None if outcome.no_room else outcome
