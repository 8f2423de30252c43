#!/usr/bin/env bash
# System packages the test suite talks to: the OpenIGTLink C++ reference library and its examples
# (compiled by the interop tests), dcmtk (storescu/echoscu as the real DICOM sending client), and
# Chromium with its WebDriver (the supervision page's browser test drives the real page headless);
# openssl makes the security tests' TLS certificates; iproute2 (ip) puts the liveness tests' peers in
# network namespaces whose link they cut.
set -euo pipefail
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq libopenigtlink-dev openigtlink-examples dcmtk openssl iproute2 g++ cmake make \
    chromium chromium-driver >/dev/null
