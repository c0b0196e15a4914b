#!/usr/bin/env bash
# System packages PanoScan needs beyond PyPI:
#   libllvm19 - Mitsuba's LLVM backend (llvm_ad_rgb); the LLVM 15 found on some machines crashes it.
#   chromium  - headless browser used by the leaderboard HTML test.
# Installed with apt-get when running as root; otherwise a message says what to install.
set -u
need=()
ldconfig -p 2>/dev/null | grep -q 'libLLVM.so.19\|libLLVM-19' || [ -e /usr/lib/x86_64-linux-gnu/libLLVM.so.19.1 ] || need+=(libllvm19)
command -v chromium >/dev/null 2>&1 || need+=(chromium)
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing system packages: ${need[*]}"
  (apt-get install -y -qq "${need[@]}" >/dev/null 2>&1 || { apt-get update -qq && apt-get install -y -qq "${need[@]}" >/dev/null; }) \
    || echo "warning: could not install ${need[*]} (Mitsuba falls back to scalar_rgb; browser tests will fail)" >&2
else
  echo "note: please install the system packages: sudo apt-get install -y ${need[*]}" >&2
  echo "      (libllvm19 for Mitsuba's fast llvm backend, chromium for the leaderboard page test)" >&2
fi
exit 0
