#!/usr/bin/env bash
# Install the few Debian/Ubuntu system packages the pipeline needs, or print the exact fix.
#   libusb-1.0-0 : open3d (roof planes, ray casting) links against it
#   proj-data    : PROJ grids, including the EGM96 geoid (egm96_15.gtx) used by the export
#   nodejs, npm  : (with --test) the Khronos glTF Validator the tests run on every GLB
set -euo pipefail
need=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
[ -e /usr/share/proj/egm96_15.gtx ] || need+=(proj-data)
if [ "${1:-}" = "--test" ]; then
  command -v node >/dev/null || need+=(nodejs)
  command -v npm >/dev/null || need+=(npm)
fi
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "installing system packages: ${need[*]}"
  (apt-get install -y -q "${need[@]}" >/dev/null 2>&1) ||
    { apt-get update -q >/dev/null && apt-get install -y -q "${need[@]}" >/dev/null; }
else
  echo "missing system packages: ${need[*]}" >&2
  echo "fix: sudo apt-get install -y ${need[*]}" >&2
  exit 2
fi
