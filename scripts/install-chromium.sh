#!/usr/bin/env bash
# Install Chromium from the Debian packages, for the headless-browser test of report.html
# (tests/system/test_report_browser.py). Needs root (or sudo) and apt.
set -euo pipefail
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends chromium
chromium --version
