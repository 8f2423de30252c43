"""Helpers shared by the test files (not a test module), by topic:

    waiting       wait_for: poll a condition with a generous timeout (a loaded machine is slow, not wrong)
    processes     chic_track (the console script), chic_listening / ports_of (--port-file), stop
    geometry      rigid_about
    dicom_intake  intake_and_track
    browser       headless_chromium
    peers         Peer: an OpenIGTLink client from a chosen loopback address, collecting what it hears
    loops         Loop: robot-sim + serve's server + operator + scanner-sim following the robot
    slicer_subprocess   SLICER_LIKE_LOADING, GUI_STUBS, run_script: the module loaded as Slicer does
    slicer_scene  pump: the module's periodic work until a condition holds

The first five are importable from `support` itself; the others import what they test (sockets,
simulators, slicer), so a test file imports them from their module.
"""
from .browser import CHROMEDRIVER, CHROMIUM, headless_chromium
from .dicom_intake import intake_and_track
from .geometry import rigid_about
from .processes import chic_listening, chic_track, ports_of, stop
from .waiting import WAIT_S, wait_for

__all__ = ["CHROMEDRIVER", "CHROMIUM", "WAIT_S", "chic_listening", "chic_track", "headless_chromium",
           "intake_and_track", "ports_of", "rigid_about", "stop", "wait_for"]
