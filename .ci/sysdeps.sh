#!/usr/bin/env bash
# Debian packages the Python dependencies need at import time (open3d, pyrealsense2: libusb-1.0).
set -euo pipefail
need=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
# Headless Chromium renders the HTML report in one test (skipped when absent).
command -v chromium >/dev/null 2>&1 || need+=(chromium)
if [ ${#need[@]} -eq 0 ]; then exit 0; fi
if [ "$(id -u)" = "0" ]; then
  echo "installing Debian packages: ${need[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq >/dev/null || true
  apt-get install -y -qq "${need[@]}" >/dev/null || {
    case " ${need[*]} " in *" libusb-1.0-0 "*) echo "error: could not install libusb-1.0-0 (needed by open3d and pyrealsense2)"; exit 1;; esac; }
else
  case " ${need[*]} " in
    *" libusb-1.0-0 "*) echo "error: missing Debian package libusb-1.0-0 (open3d and pyrealsense2 need it): run 'sudo apt-get install -y libusb-1.0-0'"; exit 1;;
  esac
  echo "note: chromium not installed; the report rendering test will be skipped"
fi
