cmake_minimum_required(VERSION 3.16.3...3.19.7 FATAL_ERROR)

project(CHICTracking)

#-----------------------------------------------------------------------------
# Extension meta-information
set(EXTENSION_HOMEPAGE "https://github.com/CHICTracking/CHICTracking#readme")
set(EXTENSION_CATEGORY "IGT")
set(EXTENSION_CONTRIBUTORS "CHICTracking developers")
set(EXTENSION_DESCRIPTION "Single-slice 6-DOF tracking of the CHIC MRI fiducial frame (and the Z-frame) for MRI-guided robots: live registration of OpenIGTLink images into a FiducialToScanner transform, reslicing, gated robot corrections and a session record.")
set(EXTENSION_ICONURL "https://raw.githubusercontent.com/CHICTracking/CHICTracking/main/CHICTracking/Resources/Icons/CHICTracking.png")
# The module panel (Testing/test_slicer_panel_picture.py renders it) and the supervision page
# (Testing/test_web_supervision.py); the test in Testing/test_slicer_cmake.py checks each file exists.
set(EXTENSION_SCREENSHOTURLS "https://raw.githubusercontent.com/CHICTracking/CHICTracking/main/docs/slicer-panel.png https://raw.githubusercontent.com/CHICTracking/CHICTracking/main/docs/supervision.png")
# OpenIGTLinkIF is used when installed; without it the module's own OpenIGTLink client is used,
# so it is not a hard dependency.
set(EXTENSION_DEPENDS "NA")

#-----------------------------------------------------------------------------
# Extension dependencies
find_package(Slicer REQUIRED)
include(${Slicer_USE_FILE})

#-----------------------------------------------------------------------------
# Extension modules
add_subdirectory(CHICTracking)

#-----------------------------------------------------------------------------
include(${Slicer_EXTENSION_GENERATE_CONFIG})
include(${Slicer_EXTENSION_CPACK})
