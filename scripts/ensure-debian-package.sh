#!/usr/bin/env bash
# Install a Debian package for the tests unless its binary is there already:
#   ensure-debian-package.sh BINARY PACKAGE "what is skipped without it" [apt-get options...]
# Without root it only says what to run (the tests that need it then skip, saying why).
set -euo pipefail
binary=$1 package=$2 skipped=$3
shift 3
if [ -x "$binary" ]; then exit 0; fi
if [ "$(id -u)" != 0 ]; then
  echo "$package missing: run 'sudo apt-get install $package' ($skipped)" >&2
  exit 0
fi
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" "$package" >/dev/null
