#!/usr/bin/env bash
# tests/vcan/run-in-vm.sh: run the vcan test suite (pytest -m vcan tests/vcan) against real SocketCAN, inside a
# throw-away VM that boots the distribution's own kernel over this machine's file system (virtme-ng + QEMU). For
# machines whose kernel has no CAN support (CI runners, containers, WSL): `ip link add dev vcan0 type vcan` fails
# there, but Debian's kernel has vcan as a module.
#
# Usage:
#   tests/vcan/run-in-vm.sh [options] [-- PYTEST-ARGS...]
#
# Options:
#   --python PY      interpreter with tvhil and pytest installed (default: $VIRTUAL_ENV/bin/python, else the
#                    repository's .venv/bin/python, else python3); the VM runs this same interpreter and venv
#   --kernel FILE    kernel image to boot (default: the newest /boot/vmlinuz-* whose modules include vcan)
#   --out DIR        keep junit.xml and the VM's console log here (default: a new temporary directory)
#   --timeout S      kill the VM after S seconds (default 900; env TVHIL_VCAN_TIMEOUT)
#   --cpus N         virtual CPUs (default 2)      --memory SIZE   guest memory (default 2G)
#   --no-install     never install anything: fail (saying what is missing) instead
#   -h, --help       this text
#   PYTEST-ARGS      passed to pytest inside the VM, e.g. -- -k candump -x
#
# What it does, in order (each install step is skipped when its result is already there):
#   1. apt-get install --no-install-recommends qemu-system-x86 linux-image-amd64 can-utils busybox-static
#      (QEMU, a kernel with the vcan module, candump/cansend/canplayer, the static busybox virtme-ng needs);
#   2. pip install virtme-ng into its own venv ($TVHIL_VNG_VENV, default ~/.cache/tvhil/vng-venv), never into
#      the project's;
#   3. boots the kernel with the host's root file system shared read-only over 9p (writes inside the guest go to
#      a RAM overlay; only --out is shared writable) and NO network device: QEMU runs with `-net none` and the
#      script refuses to boot if virtme-ng's QEMU command line would add any NIC (-netdev/-nic/hostfwd);
#   4. inside: modprobe vcan, creates vcan0 and vcan1 and brings them up (under CPU emulation also raises
#      net.core.rmem_default, see below), runs `PY -m pytest -m vcan tests/vcan -rA` (no third-party plugins,
#      no tests/conftest.py) and exits with pytest's status.
#
# Exit status: pytest's (0 = every vcan test passed). A VM that cannot be started (missing package, no kernel
# with vcan, apt/pip failure, QEMU error, timeout) prints one line saying why and exits non-zero: CI fails
# loudly, it never passes silently. Hardware virtualisation (KVM) is used when /dev/kvm works; otherwise QEMU
# emulates the CPU (TCG; Python runs 10-40x slower inside) and the tests get TVHIL_VCAN_EMULATED=1, which
# relaxes their real-time thresholds (a real-time loop cannot keep a 10 ms period there).
# Needs root (apt-get, reading /boot/vmlinuz-*, modprobe in the guest); as another user, install the packages
# above yourself and make the kernel image readable.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
self="$here/$(basename "${BASH_SOURCE[0]}")"

die() { echo "run-in-vm: cannot run the vcan suite: $*" >&2; exit 1; }
say() { echo "run-in-vm: $*" >&2; }

# ----------------------------------------------------------------------------------------------- inside the VM
if [[ "${1:-}" == "--guest" ]]; then
    shift
    py="$1" out="$2" emulated="$3"
    shift 3
    [[ "${1:-}" == "--" ]] && shift
    cd "$repo"
    echo "guest: kernel $(uname -r), $(nproc) CPUs, emulated CPU: $emulated"
    modprobe vcan || { echo "guest: modprobe vcan failed" >&2; exit 1; }
    for ch in vcan0 vcan1; do
        ip link add dev "$ch" type vcan && ip link set up "$ch" || { echo "guest: cannot create $ch" >&2; exit 1; }
    done
    ip -brief link
    if [[ $emulated == 1 ]]; then
        # A CAN_RAW socket's receive buffer (net.core.rmem_default: 208 KiB, ~250 frames) overflows within a
        # quarter of a second when the emulated CPU falls behind a played log (900 frames/s): give it 16 MiB
        # (~18,000 frames), so a slow receiver catches up instead of losing frames.
        sysctl -qw net.core.rmem_default=16777216 || echo "guest: cannot raise net.core.rmem_default" >&2
    fi
    export PYTHONDONTWRITEBYTECODE=1 RERUN_ANALYTICS=0 TELEMETRY_ENABLED=false MPLBACKEND=Agg
    export TVHIL_VCAN_EMULATED="$emulated"
    # The numba kernels (plant, controllers): compiled on the host for a generic x86-64 CPU into $out (the root is
    # read-only here, and compiling under CPU emulation would take minutes in every process); the same settings find
    # them.
    export NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR="$out/numba-cache"
    # Under CPU emulation every import costs: no third-party pytest plugins (hypothesis alone takes ~40 s to
    # import there) and not tests/conftest.py (its fixtures are unused here; its session hook starts the Rerun
    # binary), no cache writes on the read-only root.
    export PYTEST_DISABLE_PLUGIN_AUTOLOAD=1
    junit=()
    [[ -n "$out" ]] && junit=(--junitxml "$out/junit.xml")
    set +e
    "$py" -m pytest -m vcan tests/vcan --noconftest -p no:cacheprovider -rA -v "${junit[@]}" "$@"
    status=$?
    echo "guest: pytest exit status $status"
    exit "$status"
fi

# ----------------------------------------------------------------------------------------------- on the host
usage() { sed -n '2,/^set -euo/p' "$self" | sed '$d' | sed 's/^# \{0,1\}//'; }

py="" kernel="" out="" timeout_s="${TVHIL_VCAN_TIMEOUT:-900}" cpus=2 memory=2G install=1
pytest_args=()
while [[ $# -gt 0 ]]; do
    case "$1" in
        --python) py="$2"; shift 2 ;;
        --kernel) kernel="$2"; shift 2 ;;
        --out) out="$2"; shift 2 ;;
        --timeout) timeout_s="$2"; shift 2 ;;
        --cpus) cpus="$2"; shift 2 ;;
        --memory) memory="$2"; shift 2 ;;
        --no-install) install=0; shift ;;
        -h|--help) usage; exit 0 ;;
        --) shift; pytest_args=("$@"); break ;;
        *) echo "run-in-vm: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done

t_start=$(date +%s)
[[ "$(uname -s)" == Linux && "$(uname -m)" == x86_64 ]] || die "needs an x86_64 Linux host (this is $(uname -sm))"

# the interpreter the tests run with (the VM sees the same file system, so the same venv works inside)
if [[ -z "$py" ]]; then
    if [[ -n "${VIRTUAL_ENV:-}" && -x "$VIRTUAL_ENV/bin/python" ]]; then py="$VIRTUAL_ENV/bin/python"
    elif [[ -x "$repo/.venv/bin/python" ]]; then py="$repo/.venv/bin/python"
    else py="$(command -v python3 || true)"; fi
fi
[[ -n "$py" && -x "$py" ]] || die "no Python interpreter (give --python PY)"
py="$(cd "$(dirname "$py")" && pwd)/$(basename "$py")"  # absolute, but keep the venv's symlink
"$py" -c 'import tvhil, can, pytest' 2>/dev/null \
    || die "$py cannot import tvhil, can and pytest: install the project first (pip install -e '.[dev]')"

# --- 1. Debian packages -----------------------------------------------------------------------------------------
kernel_has_vcan() {  # kernel image -> true when its modules (under /lib/modules/VERSION) include vcan
    local v
    v="$(basename "$1")"; v="${v#vmlinuz-}"
    [[ -r "$1" && -d "/lib/modules/$v" && -n "$(find "/lib/modules/$v" -name 'vcan.ko*' -print -quit)" ]]
}
find_kernel() {
    local k
    for k in $(ls -1 /boot/vmlinuz-* 2>/dev/null | sort -rV); do
        if kernel_has_vcan "$k"; then echo "$k"; return 0; fi
    done
    return 1
}
static_busybox() {
    local b p
    for b in busybox-static busybox.static busybox; do
        p="$(command -v "$b" 2>/dev/null)" || continue
        case "$(LC_ALL=C ldd "$p" 2>&1 || true)" in *"not a dynamic executable"*|*"statically linked"*) return 0 ;; esac
    done
    return 1
}
missing=()
command -v qemu-system-x86_64 >/dev/null || missing+=(qemu-system-x86)
if [[ -n "$kernel" ]]; then
    kernel_has_vcan "$kernel" || die "$kernel: not readable, or no vcan module under /lib/modules/$(basename "$kernel" | sed 's/^vmlinuz-//')"
elif ! find_kernel >/dev/null; then
    missing+=(linux-image-amd64)
fi
for tool in candump cansend canplayer; do
    command -v "$tool" >/dev/null || { missing+=(can-utils); break; }
done
static_busybox || missing+=(busybox-static)
command -v ip >/dev/null || missing+=(iproute2)
command -v modprobe >/dev/null || missing+=(kmod)

if [[ ${#missing[@]} -gt 0 ]]; then
    [[ $install == 1 ]] || die "missing Debian packages: ${missing[*]} (and --no-install was given)"
    [[ $(id -u) == 0 ]] || die "missing Debian packages: ${missing[*]}; install them as root (apt-get install ${missing[*]})"
    command -v apt-get >/dev/null || die "missing: ${missing[*]}, and there is no apt-get to install them with"
    say "installing Debian packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >/dev/null 2>&1 || say "apt-get update failed; trying the install with the old lists"
    log="$(mktemp)"
    if ! apt-get install -y -qq --no-install-recommends "${missing[@]}" >"$log" 2>&1; then
        tail -n 5 "$log" >&2
        die "apt-get install ${missing[*]} failed (a package unavailable? see the lines above)"
    fi
    rm -f "$log"
fi
command -v qemu-system-x86_64 >/dev/null || die "qemu-system-x86_64 not found after installing qemu-system-x86"
static_busybox || die "no statically linked busybox (package busybox-static) after the install"
if [[ -z "$kernel" ]]; then
    kernel="$(find_kernel)" || die "no /boot/vmlinuz-* with a vcan module under /lib/modules (package linux-image-amd64)"
fi

# --- 2. virtme-ng, in its own venv ----------------------------------------------------------------------------------
vng_venv="${TVHIL_VNG_VENV:-${XDG_CACHE_HOME:-${HOME:-/root}/.cache}/tvhil/vng-venv}"
if [[ ! -x "$vng_venv/bin/vng" ]]; then
    [[ $install == 1 ]] || die "virtme-ng is not installed in $vng_venv (and --no-install was given)"
    say "installing virtme-ng into $vng_venv"
    python3 -m venv "$vng_venv" >/dev/null 2>&1 || die "python3 -m venv $vng_venv failed (python3-venv missing?)"
    log="$(mktemp)"
    if ! PIP_DISABLE_PIP_VERSION_CHECK=1 "$vng_venv/bin/pip" install -q 'virtme-ng>=1.40,<2' >"$log" 2>&1; then
        tail -n 5 "$log" >&2
        rm -rf "$vng_venv"
        die "pip install virtme-ng failed (see the lines above)"
    fi
    rm -f "$log"
fi
export PATH="$vng_venv/bin:$PATH"  # vng runs virtme-run from PATH
vng_version="$(vng --version 2>/dev/null || true)"
[[ -n "$vng_version" ]] || die "$vng_venv/bin/vng does not run"

# --- 3. the VM ------------------------------------------------------------------------------------------------------
# KVM when it works; else TCG with a CPU model without AVX (emulated AVX makes glibc's string functions and numpy
# slower than SSE code) and no Spectre mitigations (their MSR writes on every system call are slow to emulate)
emulated=1 accel=(--disable-kvm --append mitigations=off --qemu-opts="-cpu ${TVHIL_VCAN_QEMU_CPU:-Nehalem}")
if [[ "${TVHIL_VCAN_KVM:-auto}" != 0 && -r /dev/kvm && -w /dev/kvm ]] && grep -qwE 'vmx|svm' /proc/cpuinfo; then
    emulated=0 accel=()
fi
if [[ "${TVHIL_VCAN_KVM:-auto}" == 1 && $emulated == 1 ]]; then
    die "TVHIL_VCAN_KVM=1 but KVM is not usable here (/dev/kvm missing or no vmx/svm CPU flag)"
fi
if [[ -z "$out" ]]; then out="$(mktemp -d -t tvhil-vcan-XXXXXX)"; fi
mkdir -p "$out"
out="$(cd "$out" && pwd)"
# the plant's and the controllers' kernels for the guest (see the guest part): compiled here at native speed, for
# any x86-64 CPU (each controller's constructor compiles every kernel its cycles call)
say "compiling the plant's and the controllers' kernels for the guest (numba, generic x86-64) into $out/numba-cache"
NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR="$out/numba-cache" "$py" -c '
from sim.plant import compile_kernel
from tvhil.control.factory import make_controller
from tvhil.config.vehicle import load_vehicle
compile_kernel()
for name in ("lqr", "mpc"):
    make_controller(name, load_vehicle())
' || die "the plant's or a controller's kernels do not compile (numba)"

# byte-compile the project on the host: the guest's root is read-only, and compiling there costs minutes
"$py" -m compileall -q -j 0 "$repo/tvhil" "$repo/sim" "$repo/dbc" "$repo/tests" >/dev/null 2>&1 || true

guest_cmd="$(printf '%q ' bash "$self" --guest "$py" "$out" "$emulated" -- "${pytest_args[@]}")"
vng_args=(--run "$kernel" "${accel[@]}" --force-9p --user root --cpus "$cpus" --memory "$memory"
          --rwdir "$out" --cwd "$repo")

# no network: refuse to boot if the QEMU command line has any NIC
qemu_cmd="$(cd "$repo" && vng --dry-run "${vng_args[@]}" --exec true 2>&1)" \
    || die "virtme-ng cannot build the VM: $(echo "$qemu_cmd" | tail -n 1)"
if ! grep -q -- '-net none' <<<"$qemu_cmd" || grep -qE -- '-netdev|-nic |hostfwd|user,id=' <<<"$qemu_cmd"; then
    die "virtme-ng would give the VM a network device; refusing to boot (QEMU command: $qemu_cmd)"
fi

mode="KVM"
[[ $emulated == 1 ]] && mode="CPU emulation (TCG: no usable KVM here)"
say "booting $kernel with $vng_version, $mode, $cpus CPUs, $memory, no network; output in $out"
set +e
(cd "$repo" && timeout -k 15 "$timeout_s" vng "${vng_args[@]}" --exec "$guest_cmd" </dev/null) 2>&1 | tee "$out/console.log"
status=${PIPESTATUS[0]}
set -e
elapsed=$(( $(date +%s) - t_start ))
if [[ $status == 124 || $status == 137 ]]; then
    die "the VM did not finish within ${timeout_s}s (killed; see $out/console.log)"
fi
if ! grep -q '^guest: pytest exit status' "$out/console.log"; then
    die "the VM did not run the tests (exit status $status; see $out/console.log)"
fi
say "vcan suite in the VM: exit status $status, ${elapsed}s end to end (junit: $out/junit.xml)"
exit "$status"
