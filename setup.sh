#!/usr/bin/env bash
# One-command, idempotent setup for a fresh Debian 12/13 machine (CPU or GPU):
#   1. a Vulkan driver SAPIEN can render with (Mesa lavapipe >= 24.3 on CPU machines),
#   2. .venv with ms-imagine installed editable with [dev,ray].
# A second run finds its stamp and returns in well under a second.
set -euo pipefail
cd "$(dirname "$0")"

VENV=.venv
PY="$VENV/bin/python"
STAMP="$VENV/.ms-imagine-setup"
want_stamp="$(cat pyproject.toml setup.sh | sha256sum | cut -d' ' -f1)"

if [[ -f "$STAMP" && "$(cat "$STAMP")" == "$want_stamp" ]]; then
    echo "setup: up to date (rm $STAMP to force)"
    exit 0
fi

as_root() { if [[ $(id -u) -eq 0 ]]; then "$@"; else sudo "$@"; fi; }

render_ok() {
    # SAPIEN needs a device with VK_KHR_external_semaphore_fd; creating a render system proves it.
    "$PY" - <<'PYEOF' >/dev/null 2>&1
import sapien
sapien.render.RenderSystem()
PYEOF
}

install_vulkan() {
    local codename
    codename="$(. /etc/os-release && echo "${VERSION_CODENAME:-}")"
    export DEBIAN_FRONTEND=noninteractive
    local pkgs=(libvulkan1 mesa-vulkan-drivers vulkan-tools libegl1 libgl1)
    if [[ "$codename" == "bookworm" ]]; then
        # Debian 12 ships Mesa 22.3, whose lavapipe lacks what SAPIEN needs; backports has 25.x.
        local list=/etc/apt/sources.list.d/bookworm-backports.list
        if [[ ! -f "$list" ]]; then
            echo "deb http://deb.debian.org/debian bookworm-backports main" | as_root tee "$list" >/dev/null
        fi
        as_root apt-get update -qq
        as_root apt-get install -y -qq -t bookworm-backports "${pkgs[@]}"
    else
        as_root apt-get update -qq
        as_root apt-get install -y -qq "${pkgs[@]}"
    fi
}

# --- Python environment -------------------------------------------------------
if [[ ! -x "$PY" ]]; then
    echo "setup: creating $VENV"
    python3 -m venv "$VENV"
fi
pip_install() {
    # this machine's pip config lists local indexes that may be absent; hide only that noise
    "$PY" -m pip install -q "$@" 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }
    return "${PIPESTATUS[0]}"
}
pip_install --upgrade pip setuptools wheel
# torch first and pinned, so nothing later can pull a CUDA build
pip_install "torch==2.13.0"
pip_install -e ".[dev,ray]"

# --- Vulkan ---------------------------------------------------------------------
if render_ok; then
    echo "setup: SAPIEN found a render device"
else
    echo "setup: no usable Vulkan device; installing Mesa lavapipe"
    install_vulkan
    if ! render_ok; then
        echo "setup: ERROR: SAPIEN still finds no render device." >&2
        echo "  SAPIEN needs Vulkan with VK_KHR_external_semaphore_fd (Mesa lavapipe >= 24.3 on CPU)." >&2
        echo "  Check with: vulkaninfo --summary" >&2
        "$PY" -c "import sapien; sapien.render.RenderSystem()" || true
        exit 1
    fi
    echo "setup: SAPIEN found a render device"
fi

echo "$want_stamp" > "$STAMP"
echo "setup: done"
