#!/usr/bin/env bash
# The browser the dashboard tests drive (tests/e2e/test_dashboard_browser.py): Debian's chromium, installed from the
# distribution's packages when missing. Playwright only drives it (its executable_path); nothing downloads a browser.
set -euo pipefail
if command -v chromium >/dev/null 2>&1; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null
command -v chromium
