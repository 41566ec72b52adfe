#!/usr/bin/env bash
# Start N PX4 SITL (SIH, headless) instances: launch_px4_sih.sh N [MANIFEST]
#
# Instance i = FIRST + i (FIRST from PX4_FIRST_INSTANCE, default 0) gets
# MAV_SYS_ID i+1 and sends its offboard/API link to UDP 14540+i (from
# 14580+i; the GCS listens with `--connect NAME=udpin:0.0.0.0:1454i`); SIH's
# ground truth (HIL_STATE_QUATERNION) goes from 19450+i to 19410+i.
# Home comes from MANIFEST (the px4 vehicle with that instance) or
# PX4_HOME_LAT/LON/ALT. Parameters: px4_sih.params, as PX4_PARAM_<NAME>.
# Each instance runs in its own empty work directory under WORK (default
# $PWD): PX4 links `etc` there itself (a real etc/ directory stops it).
#
# Needs PX4_SITL_BIN (the px4 binary of a SIH build, next to its etc/ as
# ../etc) or PX4_DIR (a PX4-Autopilot checkout built with make px4_sitl_default).
# Exits non-zero with PX4's own error line if an instance does not come up
# within PX4_START_TIMEOUT s (default 30); stops every instance on exit.
set -euo pipefail
N=${1:?usage: launch_px4_sih.sh N [MANIFEST]}
MANIFEST=${2:-}
FIRST=${PX4_FIRST_INSTANCE:-0}
WORK=${WORK:-$PWD}
TIMEOUT=${PX4_START_TIMEOUT:-30}
HERE=$(cd "$(dirname "$0")" && pwd)
BIN=${PX4_SITL_BIN:-${PX4_DIR:?set PX4_DIR or PX4_SITL_BIN}/build/px4_sitl_default/bin/px4}
[ -x "$BIN" ] || { echo "launch_px4_sih.sh: $BIN is not an executable px4 binary" >&2; exit 2; }
BINDIR=$(cd "$(dirname "$BIN")" && pwd)
ROOT=$(cd "$BINDIR/.." && pwd)
[ -f "$ROOT/etc/init.d-posix/rcS" ] || { echo "launch_px4_sih.sh: no $ROOT/etc/init.d-posix/rcS next to $BIN" >&2; exit 2; }
home() {  # home LAT LON ALT of instance $1 from the manifest, if any
  [ -n "$MANIFEST" ] || return 1
  python3 - "$MANIFEST" "$1" <<'PY'
import sys, yaml
doc = yaml.safe_load(open(sys.argv[1]))
for v in doc["vehicles"].values():
    if v["autopilot"] == "px4" and int(v["instance"]) == int(sys.argv[2]):
        print(v["home"]["lat"], v["home"]["lon"], v["home"]["alt"]); break
else:
    sys.exit(1)
PY
}
# The parameters as environment variables (PX4_PARAM_NAME=VALUE).
params=()
while read -r name value _; do
  [[ -z "$name" || "$name" == \#* ]] && continue
  params+=("PX4_PARAM_$name=$value")
done < "$HERE/px4_sih.params"
pids=()
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT
trap 'exit 130' INT TERM
for ((k = 0; k < N; k++)); do
  i=$((FIRST + k))
  work="$WORK/px4_instance_$i"
  mkdir -p "$work"
  [ ! -d "$work/etc" ] || [ -L "$work/etc" ] || { echo "launch_px4_sih.sh: $work/etc is a real directory; PX4 needs to link etc itself" >&2; exit 2; }
  # PX4 runs its modules as px4-NAME symbolic links to px4; a copied tree may
  # have lost them (plain files holding "px4"): make them in a bin dir of our own.
  bindir=$BINDIR
  if [ ! -L "$BINDIR/px4-commander" ]; then
    bindir="$work/bin"
    mkdir -p "$bindir"
    ln -sf "$BINDIR/px4" "$bindir/px4"
    cp -f "$BINDIR/px4-alias.sh" "$bindir/px4-alias.sh"
    for m in $(sed -n "s/^alias [^=]*='\(px4-[A-Za-z0-9_]*\) .*/\1/p" "$BINDIR/px4-alias.sh" | sort -u); do
      ln -sf px4 "$bindir/$m"
    done
  fi
  homeenv=()
  if read -r lat lon alt < <(home "$i"); then
    homeenv=("PX4_HOME_LAT=$lat" "PX4_HOME_LON=$lon" "PX4_HOME_ALT=$alt")
  fi
  ( cd "$work" && exec env PX4_SYS_AUTOSTART=10040 PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx HEADLESS=1 \
      "${homeenv[@]}" "${params[@]}" PATH="$bindir:$PATH" "$bindir/px4" -i "$i" -d "$ROOT/etc" \
      < /dev/null > "$work/px4.log" 2>&1 ) &
  pids+=($!)
done
# Wait until each instance says its startup script succeeded; fail loudly otherwise.
for ((k = 0; k < N; k++)); do
  i=$((FIRST + k)); work="$WORK/px4_instance_$i"; pid=${pids[$k]}
  deadline=$((SECONDS + TIMEOUT))
  until grep -q "Startup script returned successfully" "$work/px4.log" 2>/dev/null; do
    err=$(grep -m1 -E "Error opening startup file|Startup script returned with return value|ERROR \[(init|px4)\]|Startup script empty" "$work/px4.log" 2>/dev/null || true)
    if [ -n "$err" ] || ! kill -0 "$pid" 2>/dev/null || [ $SECONDS -ge $deadline ]; then
      echo "launch_px4_sih.sh: PX4 instance $i did not come up: ${err:-no startup line within $TIMEOUT s} (log $work/px4.log)" >&2
      exit 1
    fi
    sleep 0.2
  done
  echo "PX4 SIH instance $i started: MAV_SYS_ID $((i + 1)), API link udp $((14540 + i)), ground truth udp $((19410 + i)), log $work/px4.log"
done
wait
