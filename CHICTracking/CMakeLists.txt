#-----------------------------------------------------------------------------
set(MODULE_NAME CHICTracking)

#-----------------------------------------------------------------------------
# Every file is listed (Testing/test_slicer_cmake.py checks it against the tree): Slicer installs
# only what is listed here, keeping the Logic/ and Widget/ folders next to CHICTracking.py, which
# makes them importable as CHICTracking.Logic and CHICTracking.Widget (see CHICTracking.py).
set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  Logic/__init__.py
  Logic/bench.py
  Logic/bench_dicom.py
  Logic/bench_net.py
  Logic/brp_session.py
  Logic/classification.py
  Logic/cli.py
  Logic/correction.py
  Logic/crlb.py
  Logic/demo.py
  Logic/dicom_intake.py
  Logic/dicom_publish.py
  Logic/dicom_server.py
  Logic/fiducial_check.py
  Logic/fiducial_command.py
  Logic/fiducial_model.py
  Logic/folder_watcher.py
  Logic/history_command.py
  Logic/igtl_crc.py
  Logic/igtl_messages.py
  Logic/igtl_transport.py
  Logic/image_io.py
  Logic/live_tracking.py
  Logic/mrml_connections.py
  Logic/mrml_display.py
  Logic/mrml_logic.py
  Logic/mrml_reslice.py
  Logic/mrml_session.py
  Logic/mrml_volume.py
  Logic/net_commands.py
  Logic/pose_model.py
  Logic/pose_thesis.py
  Logic/progress.py
  Logic/register_command.py
  Logic/registration.py
  Logic/replay.py
  Logic/robot_link.py
  Logic/robot_sim.py
  Logic/sample_data.py
  Logic/scanner_sim.py
  Logic/simulate.py
  Logic/simulate_command.py
  Logic/spot_detection.py
  Logic/spot_model.py
  Logic/thesis_parameters.py
  Logic/tracking_area.py
  Logic/tracking_db.py
  Logic/tracking_pipeline.py
  Logic/tracking_server.py
  Logic/tracking_worker.py
  Logic/transforms.py
  Logic/zframe_reference.py
  Widget/ui_contract.py
  Widget/widget.py
  )

set(MODULE_PYTHON_RESOURCES
  Logic/models/chic.json
  Logic/models/zframe.json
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
