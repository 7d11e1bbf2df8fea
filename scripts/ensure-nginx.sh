#!/usr/bin/env bash
# The deployment test (tests/test_deploy.py) runs Debian's nginx as the TLS reverse proxy of
# docs/deployment.md: it starts its own nginx on loopback ports and never uses the system one.
set -euo pipefail
if [ -x /usr/sbin/nginx ]; then exit 0; fi
if [ "$(id -u)" != 0 ]; then
  echo "nginx missing: run 'sudo apt-get install nginx' (the deployment test will be skipped)" >&2
  exit 0
fi
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends nginx >/dev/null
# Installed for the test only: Debian's package starts a default site on port 80 where a
# service manager runs; leave it stopped (docs/deployment.md enables it when you deploy).
if command -v systemctl >/dev/null && systemctl is-active --quiet nginx 2>/dev/null; then
  systemctl disable --now nginx >/dev/null 2>&1 || true
fi
