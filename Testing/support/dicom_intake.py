"""A tracking database filled through the real intake and worker."""


def intake_and_track(db_path, store_dir, files, crop: bool = False, session_name: str = "test", config=None):
    """Take DICOM ``files`` in through the intake and track them all with the worker (``crop``:
    in the valid tracking area; ``config``: a whole PipelineConfig instead). Returns (open
    TrackingDB, session id)."""
    from CHICTracking.Logic.dicom.database import TrackingDB
    from CHICTracking.Logic.dicom.intake import Intake
    from CHICTracking.Logic.dicom.worker import TrackingWorker
    from CHICTracking.Logic.tracking.pipeline import PipelineConfig, TrackingPipeline
    db = TrackingDB(db_path)
    session = db.start_session(session_name)
    worker = TrackingWorker(db, TrackingPipeline(config or PipelineConfig(crop=crop)))
    intake = Intake(db, store_dir, session, on_stored=worker.submit, budget=worker.budget)
    worker.start()
    for path in files:
        assert intake.accept_part10(path.read_bytes(), sender="test").ok
    assert worker.wait_idle(120)
    worker.stop()
    return db, session
