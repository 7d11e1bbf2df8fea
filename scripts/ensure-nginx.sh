#!/usr/bin/env bash
# The deployment test (tests/test_deploy.py) runs Debian's nginx as the TLS reverse proxy of
# docs/deployment.md: it starts its own nginx on loopback ports and never uses the system one.
set -euo pipefail
if [ -x /usr/sbin/nginx ]; then exit 0; fi
bash "$(dirname "$0")/ensure-debian-package.sh" /usr/sbin/nginx nginx \
  "the deployment test will be skipped" --no-install-recommends
# Installed for the test only: Debian's package starts a default site on port 80 where a
# service manager runs; leave it stopped (docs/deployment.md enables it when you deploy).
if [ -x /usr/sbin/nginx ] && command -v systemctl >/dev/null \
  && systemctl is-active --quiet nginx 2>/dev/null; then
  systemctl disable --now nginx >/dev/null 2>&1 || true
fi
