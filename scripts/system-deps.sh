#!/bin/sh
# Debian packages facecli needs beyond Python wheels, installed only when missing (idempotent).
#
#   libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri   offscreen OpenGL through EGL on Mesa's
#                                                  software rasterizer (llvmpipe): `facecli render`
#   libglx-mesa0 xvfb xauth + the X client libs   the interactive viewer (polyscope opens its
#                                                  window with GLFW on X11; tests run it under Xvfb)
#
# Usage: sh scripts/system-deps.sh [--check]
#   --check  only report what is missing (exit 1 if anything is), install nothing.
# Without root (or sudo without a password) or apt-get it prints what to install and exits 0, so
# the rest of the build goes on; `facecli render` then fails with a clear message and the viewer
# tests skip, saying why.
set -eu

PACKAGES="libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglx-mesa0 xvfb xauth
libx11-6 libx11-xcb1 libxrandr2 libxinerama1 libxcursor1 libxi6 libxxf86vm1"

missing=""
for p in $PACKAGES; do
    status=$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null || true)
    case "$status" in
        *" installed") ;;
        *) missing="$missing $p" ;;
    esac
done

if [ -z "$missing" ]; then
    exit 0
fi
if [ "${1:-}" = "--check" ]; then
    echo "system-deps: missing Debian packages:$missing" >&2
    exit 1
fi
if ! command -v apt-get >/dev/null 2>&1; then
    echo "system-deps: warning: no apt-get here; install the equivalents of:$missing" >&2
    exit 0
fi
if [ "$(id -u)" -eq 0 ]; then
    SUDO=""
elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
    SUDO="sudo -n"
else
    echo "system-deps: warning: not root; to render figures and run the viewer, run:" >&2
    echo "  sudo apt-get install -y --no-install-recommends$missing" >&2
    exit 0
fi

echo "system-deps: installing$missing" >&2
export DEBIAN_FRONTEND=noninteractive
if ! { $SUDO apt-get update -qq && $SUDO apt-get install -y -qq --no-install-recommends $missing; } >&2; then
    echo "system-deps: warning: apt-get failed; rendering and the viewer tests need:$missing" >&2
fi
exit 0
