#!/usr/bin/env bash
# The browser tests drive Debian's chromium (never a downloaded browser build).
set -euo pipefail
bash "$(dirname "$0")/ensure-debian-package.sh" /usr/bin/chromium chromium \
  "browser tests will be skipped"
