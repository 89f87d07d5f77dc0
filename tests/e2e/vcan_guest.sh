#!/usr/bin/env bash
# The vcan tests in an emulated guest kernel (this machine's kernel has no CAN).
#
#   tests/e2e/vcan_guest.sh [WORKDIR]          (default /tmp/locomon-vcan; .ci/run calls it)
#
# Host side: the Debian kernel package linux-image-amd64's image and modules are extracted with
# dpkg-deb -x (not installed); a 16 s recording of the paper fault case is simulated and
# stretched STRETCH times for canplayer (the guest runs Python 12-20x slower); numba's cache is
# primed on the host for NUMBA_CPU_NAME=generic in an --rwdir, so the guest loads it instead of
# compiling. Then ONE guest boot (virtme-ng, qemu TCG, --disable-kvm) runs tests/e2e/vcan_inside.sh,
# which brings up vcan0/vcan1 (MTU 72) and runs `pytest -m vcan` (tests/e2e/test_vcan.py).
# Needs on the host: qemu-system-x86 busybox-static kmod udev can-utils (apt) and virtme-ng (pip).
# Every stage has a time limit; the guest's exit status comes back through WORKDIR/rw/rc.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/../.." && pwd)"
WORK="${1:-/tmp/locomon-vcan}"
PY="$ROOT/.venv/bin/python"
STRETCH="${LOCOMON_VCAN_STRETCH:-5}"
export PATH="$ROOT/.venv/bin:$PATH"
mkdir -p "$WORK/rw"
say() { echo "[vcan $(date -u +%H:%M:%S)] $*"; }

for tool in qemu-system-x86_64 busybox canplayer vng; do
  command -v "$tool" >/dev/null || { echo "vcan_guest: $tool missing (see .ci/run)" >&2; exit 2; }
done

# --- the kernel (Debian's generic amd64 image: its modules include vcan and can-raw) ---------------
if ! ls "$WORK"/kernel/boot/vmlinuz-* >/dev/null 2>&1; then
  PKG="$(apt-cache depends linux-image-amd64 | awk '/Depends: linux-image-/{print $2; exit}')"
  [ -n "$PKG" ] || { echo "vcan_guest: no linux-image-amd64 candidate (apt-get update?)" >&2; exit 2; }
  say "downloading $PKG"
  (cd "$WORK" && timeout 600 apt-get download "$PKG")
  timeout 300 dpkg-deb -x "$WORK/$PKG"_*.deb "$WORK/kernel"
fi
VMLINUZ="$(ls "$WORK"/kernel/boot/vmlinuz-* | head -1)"
KVER="${VMLINUZ##*/vmlinuz-}"
say "kernel $KVER"

# --- the recording, stretched for canplayer, and the reference run on the host ------------------
RW="$WORK/rw"
rm -f "$RW/rc" "$RW"/result-*.json
SIM_S="${LOCOMON_VCAN_SECONDS:-16}"  # the paper faults' alarms are raised 12-15 s in
if [ ! -f "$RW/rec/recording.blf" ] || [ "$(cat "$RW/rec/seconds" 2>/dev/null)" != "$SIM_S" ]; then
  say "simulating $SIM_S s of the paper fault case"
  timeout 300 "$PY" - "$ROOT" "$RW" "$SIM_S" <<'PYEOF'
import subprocess, sys
from pathlib import Path
import yaml
root, rw = Path(sys.argv[1]), Path(sys.argv[2])
scn = yaml.safe_load((root / "config/scenarios/paper-fault-case.yaml").read_text())
scn["config"] = str(root / "config/locomon.yaml")
scn["duration_s"] = float(sys.argv[3])
scn.pop("layout", None)
(rw / "scenario.yaml").write_text(yaml.safe_dump(scn))
subprocess.run([sys.executable, str(root / "tools/simulate.py"), str(rw / "scenario.yaml"), "--out", str(rw / "rec"),
                "--no-progress"], check=True, timeout=280)
(rw / "rec" / "seconds").write_text(sys.argv[3])
PYEOF
fi
timeout 120 "$PY" - "$RW/rec/recording.blf" "$RW/rec/slow.log" "$STRETCH" <<'PYEOF'
import sys
from locomon_edge.frames import read_frames, write_frames
b = read_frames(sys.argv[1])
b.timestamp = (b.timestamp - b.timestamp[0]) * float(sys.argv[3])
write_frames(sys.argv[2], b)
print(f"{len(b)} frames, {b.timestamp[-1]:.1f} s at the stretched pace")
PYEOF

export NUMBA_CACHE_DIR="$RW/numba-cache" NUMBA_CPU_NAME=generic
say "priming the numba cache (generic CPU) on the host"
timeout 600 "$PY" -m locomon_edge.cli --log-level WARNING run --replay "$RW/rec/recording.blf" --speed max \
  --state-dir "$RW/prime-state" --fresh --zenoh-listen tcp/127.0.0.1:0

# --- one guest boot for all vcan tests ---------------------------------------------------------
say "booting the guest (qemu TCG) and running the vcan tests in it"
set +e
timeout "${LOCOMON_VCAN_TIMEOUT:-1800}" vng --run "$VMLINUZ" --disable-kvm --cpus 2 --memory 2G \
  --qemu-opts="-cpu qemu64,+ssse3,+sse4.1,+sse4.2,+popcnt" --append=no5lvl --rwdir="$RW" \
  --exec "$ROOT/tests/e2e/vcan_inside.sh $ROOT $RW $WORK/kernel/lib/modules/$KVER $STRETCH" 2>&1 | cat
VNG_RC=${PIPESTATUS[0]}
set -e
if [ ! -f "$RW/rc" ]; then
  echo "vcan_guest: the guest left no exit status (vng exit $VNG_RC)" >&2
  exit 1
fi
RC="$(cat "$RW/rc")"
say "guest tests exit status $RC (vng $VNG_RC)"
exit "$RC"
