#-----------------------------------------------------------------------------
set(MODULE_NAME CHICTracking)

#-----------------------------------------------------------------------------
# Every file is listed (Testing/test_slicer_cmake.py checks it against the tree): Slicer installs
# only what is listed here, keeping the Logic/ and Widget/ folders next to CHICTracking.py, which
# makes them importable as CHICTracking.Logic and CHICTracking.Widget (see CHICTracking.py).
set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  Logic/__init__.py
  Logic/bench/__init__.py
  Logic/bench/accuracy.py
  Logic/bench/dicom_intake.py
  Logic/bench/dicom_memory.py
  Logic/bench/network.py
  Logic/bench/scan_plane.py
  Logic/bench/soak.py
  Logic/bench/stream_integrity.py
  Logic/bench/zframe_reference.py
  Logic/cli/__init__.py
  Logic/cli/__main__.py
  Logic/cli/arguments.py
  Logic/cli/bench.py
  Logic/cli/dicom.py
  Logic/cli/fiducial.py
  Logic/cli/main.py
  Logic/cli/network.py
  Logic/cli/progress.py
  Logic/cli/register.py
  Logic/cli/simulate.py
  Logic/core/__init__.py
  Logic/core/classification.py
  Logic/core/continuity.py
  Logic/core/correction.py
  Logic/core/crlb.py
  Logic/core/errors.py
  Logic/core/fiducial_check.py
  Logic/core/fiducial_model.py
  Logic/core/image_io.py
  Logic/core/kernel_cache.py
  Logic/core/pose_model.py
  Logic/core/pose_thesis.py
  Logic/core/registration.py
  Logic/core/simulate.py
  Logic/core/spot_detection.py
  Logic/core/spot_model.py
  Logic/core/thesis_parameters.py
  Logic/core/transforms.py
  Logic/dicom/__init__.py
  Logic/dicom/admission.py
  Logic/dicom/audit_store.py
  Logic/dicom/database.py
  Logic/dicom/folder_watcher.py
  Logic/dicom/intake.py
  Logic/dicom/memory_budget.py
  Logic/dicom/peer_policy.py
  Logic/dicom/publish.py
  Logic/dicom/replay.py
  Logic/dicom/server.py
  Logic/dicom/tls.py
  Logic/dicom/worker.py
  Logic/igtl/__init__.py
  Logic/igtl/access.py
  Logic/igtl/audit.py
  Logic/igtl/brp_procedure.py
  Logic/igtl/brp_protocol.py
  Logic/igtl/brp_session.py
  Logic/igtl/crc.py
  Logic/igtl/messages.py
  Logic/igtl/plain_robot.py
  Logic/igtl/robot_link.py
  Logic/igtl/robot_reports.py
  Logic/igtl/throttle.py
  Logic/igtl/tracking_server.py
  Logic/igtl/transport.py
  Logic/mrml/__init__.py
  Logic/mrml/brp_link.py
  Logic/mrml/connections.py
  Logic/mrml/display.py
  Logic/mrml/logic.py
  Logic/mrml/plot.py
  Logic/mrml/reslice.py
  Logic/mrml/scan_plane_link.py
  Logic/mrml/session.py
  Logic/mrml/volume.py
  Logic/sim/__init__.py
  Logic/sim/demo.py
  Logic/sim/plane_following.py
  Logic/sim/robot_sim.py
  Logic/sim/sample_data.py
  Logic/sim/scanner_sim.py
  Logic/sim/streams.py
  Logic/tracking/__init__.py
  Logic/tracking/latest_wins.py
  Logic/tracking/pipeline.py
  Logic/tracking/scan_plane.py
  Logic/tracking/status.py
  Logic/tracking/tracking_area.py
  Logic/web/__init__.py
  Logic/web/app.py
  Logic/web/feed.py
  Logic/web/server.py
  Logic/web/snapshot.py
  Widget/panel_text.py
  Widget/ui_contract.py
  Widget/widget.py
  )

set(MODULE_PYTHON_RESOURCES
  Logic/core/models/chic.json
  Logic/core/models/zframe.json
  Logic/web/static/index.html
  Logic/web/static/supervision.css
  Logic/web/static/supervision.js
  Resources/Icons/CHICSimulatedSeries.png
  Resources/Icons/CHICTracking.png
  Resources/Icons/ZFrameCoverTemplate.png
  Resources/SampleData/CoverTemplateMasked-ZFrameRegistration-baseline.tfm
  Resources/SampleData/CoverTemplateMasked.nrrd
  Resources/SampleData/License.txt
  Resources/UI/CHICTracking.ui
  )

#-----------------------------------------------------------------------------
slicerMacroBuildScriptedModule(
  NAME ${MODULE_NAME}
  SCRIPTS ${MODULE_PYTHON_SCRIPTS}
  RESOURCES ${MODULE_PYTHON_RESOURCES}
  WITH_GENERIC_TESTS
  )

#-----------------------------------------------------------------------------
if(BUILD_TESTING)
  # Runs CHICTrackingTest (simulated slice -> pose -> transform node) inside Slicer.
  slicer_add_python_unittest(SCRIPT ${MODULE_NAME}.py)
endif()
