#!/usr/bin/env bash
# Idempotent set-up of wirebonder_ff on a machine without a ROS install:
# .venv at the repository root, pinned requirements (ROS 2 from PyPI wheels), the package
# itself (editable, so `python -m wirebonder_ff.reproduce` works), and a colcon build into
# build/ install/ log/ at the repository root (install/wirebonder_ff/lib/wirebonder_ff/<exe>
# is what `ros2 run wirebonder_ff <exe>` executes).
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "${root}"
start=${SECONDS}
say() { echo "[setup] $*"; }
# pip's output goes to a log that is shown only when pip fails
pip_log="${root}/.venv/pip_setup.log"
pip_q() {
    if ! "${vpy}" -m pip --disable-pip-version-check "$@" > "${pip_log}" 2>&1; then
        grep -v '^WARNING: Location' "${pip_log}" >&2 || true
        say "pip $* FAILED (full log: ${pip_log})"
        exit 1
    fi
}

python_bin="${WBFF_PYTHON:-python3}"  # interpreter for the venv
if [ ! -x .venv/bin/python ]; then
    say "creating .venv with $(${python_bin} --version 2>&1)"
    "${python_bin}" -m venv .venv
else
    say ".venv exists"
fi
vpy="${root}/.venv/bin/python"
# colcon crawls the base path; keep it out of the venv (it holds third-party setup.py files)
touch .venv/COLCON_IGNORE

# The pinned requirements are installed only when requirements.txt changed since the last
# successful install (a stamp in .venv), so a second run takes seconds.
stamp=.venv/.wirebonder_ff_requirements.sha256
want="$(sha256sum requirements.txt | cut -d' ' -f1)"
if [ ! -f "${stamp}" ] || [ "$(cat "${stamp}")" != "${want}" ]; then
    say "upgrading pip"
    pip_q install --upgrade 'pip==26.3'
    say "installing requirements.txt"
    pip_q install -r requirements.txt
    echo "${want}" > "${stamp}"
else
    say "requirements.txt already installed"
fi

say "installing wirebonder_ff into .venv (editable)"
pip_q install --no-deps --no-build-isolation -e .

# shellcheck disable=SC1091
. scripts/env.sh

say "colcon build"
mkdir -p log
if ! colcon --log-base log build --base-paths "${root}" --build-base build \
        --install-base install --packages-select wirebonder_ff > log/colcon_build.out 2>&1; then
    cat log/colcon_build.out
    say "colcon build FAILED (log: log/colcon_build.out)"
    exit 1
fi

pkg_type="$(colcon list --base-paths "${root}" --packages-select wirebonder_ff | awk '{print $3}')"
if [ "${pkg_type}" != "(ros.ament_python)" ]; then
    say "colcon sees wirebonder_ff as '${pkg_type}', expected (ros.ament_python)"
    exit 1
fi

exe_dir=install/wirebonder_ff/lib/wirebonder_ff
for exe in plant_simulator controller ilc_learner bringup reproduce benchmarks learn; do
    if [ ! -x "${exe_dir}/${exe}" ]; then
        say "missing executable ${exe_dir}/${exe}"
        exit 1
    fi
    shebang="$(head -n1 "${exe_dir}/${exe}")"
    case "${shebang}" in
        "#!${root}/.venv/bin/python"*) ;;
        *) say "${exe_dir}/${exe} has shebang '${shebang}', expected the .venv python"; exit 1 ;;
    esac
done
say "ok: colcon type ros.ament_python, executables in ${exe_dir} ($(( SECONDS - start )) s)"
