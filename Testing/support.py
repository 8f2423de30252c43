"""Helpers shared by the test files (not a test module)."""
import time

import numpy as np

from CHICTracking.Logic.core.transforms import exp_so3, rigid


def wait_for(predicate, timeout: float = 5.0, interval: float = 0.01) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` seconds pass; returns its last verdict."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def rigid_about(axis, angle_deg, translation) -> np.ndarray:
    """4x4 rigid transform: a rotation of ``angle_deg`` about ``axis``, then ``translation`` (mm)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return rigid(exp_so3(axis * np.radians(angle_deg)), translation)


def intake_and_track(db_path, store_dir, files, crop: bool = False, session_name: str = "test"):
    """Take DICOM ``files`` in through the intake and track them all with the worker (``crop``:
    in the valid tracking area). Returns (open TrackingDB, session id)."""
    from CHICTracking.Logic.dicom.database import TrackingDB
    from CHICTracking.Logic.dicom.intake import Intake
    from CHICTracking.Logic.dicom.worker import TrackingWorker
    from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline
    db = TrackingDB(db_path)
    session = db.start_session(session_name)
    worker = TrackingWorker(db, TrackingPipeline(PipelineConfig(crop=crop)))
    intake = Intake(db, store_dir, session, on_stored=worker.submit, budget=worker.budget)
    worker.start()
    for path in files:
        assert intake.accept_part10(path.read_bytes(), sender="test").ok
    assert worker.wait_idle(120)
    worker.stop()
    return db, session


def chic_track(*args) -> list:
    """A `chic-track` command line as a user types it: the console script the install put beside
    this Python (not `python -m`, which would bypass the entry point)."""
    import sys
    from pathlib import Path
    script = Path(sys.executable).with_name("chic-track")
    assert script.exists(), f"{script}: the package is not installed (pip install -e .)"
    return [str(script), *args]


CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"


def headless_chromium():
    """Debian's chromium through its chromium-driver (Selenium), headless, with a window large
    enough for the whole supervision page; nothing is downloaded."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1600,1100"):
        options.add_argument(argument)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
