#!/usr/bin/env bash
# System packages the test suite talks to: the OpenIGTLink C++ reference library and its examples
# (compiled by the interop tests) and dcmtk (storescu/echoscu as the real DICOM sending client).
set -euo pipefail
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq libopenigtlink-dev openigtlink-examples dcmtk g++ cmake make >/dev/null
