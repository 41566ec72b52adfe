#!/usr/bin/env bash
# Start N PX4 SITL (SIH, no simulator GUI) instances: launch_px4_sih.sh N [MANIFEST]
#
# Instance i (0-based) gets MAV_SYS_ID i+1 and sends its offboard/API MAVLink
# link to UDP 14540+i (the GCS listens there: `--connect NAME=udpin:0.0.0.0:1454i`).
# Home comes from MANIFEST (the vehicle with that instance) or PX4_HOME_LAT/LON/ALT.
# Needs PX4_DIR (a PX4-Autopilot checkout built with `make px4_sitl_default`)
# or PX4_SITL_BIN (the px4 binary). Stops every instance on Ctrl-C.
set -euo pipefail
N=${1:?usage: launch_px4_sih.sh N [MANIFEST]}
MANIFEST=${2:-}
HERE=$(cd "$(dirname "$0")" && pwd)
BIN=${PX4_SITL_BIN:-${PX4_DIR:?set PX4_DIR or PX4_SITL_BIN}/build/px4_sitl_default/bin/px4}
ROOT=$(cd "$(dirname "$BIN")/.." && pwd)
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
pids=()
trap 'kill "${pids[@]}" 2>/dev/null || true' EXIT INT TERM
for ((i = 0; i < N; i++)); do
  work="$PWD/px4_instance_$i"
  mkdir -p "$work"
  # Defaults applied before the airframe starts (etc/extras.txt is read by rcS).
  mkdir -p "$work/etc"
  grep -E '^param set-default' "$HERE/px4_sih.params" > "$work/etc/extras.txt"
  if read -r lat lon alt < <(home "$i"); then
    export PX4_HOME_LAT=$lat PX4_HOME_LON=$lon PX4_HOME_ALT=$alt
  fi
  ( cd "$work" && PX4_SYS_AUTOSTART=10040 PX4_SIMULATOR=sihsim PX4_SIM_MODEL=sihsim_quadx \
      "$BIN" -i "$i" -d "$ROOT/etc" > "$work/px4.log" 2>&1 ) &
  pids+=($!)
  echo "PX4 SIH instance $i: MAV_SYS_ID $((i + 1)), API link udp 14540+$i=$((14540 + i)), log $work/px4.log"
done
wait
