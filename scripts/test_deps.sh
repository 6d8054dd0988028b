#!/usr/bin/env bash
# Test-only system packages: Debian's chromium for the headless check of the HTML report.
# Installed through apt-get when running as root and missing; otherwise the test skips (and says so).
set -uo pipefail
command -v chromium >/dev/null 2>&1 && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing chromium for the report test"
  (apt-get update -qq >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
    || echo "chromium could not be installed: the headless report test will be skipped" >&2
else
  echo "chromium not found (apt-get install chromium): the headless report test will be skipped" >&2
fi
exit 0
