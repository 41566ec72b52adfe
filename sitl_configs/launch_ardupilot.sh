#!/usr/bin/env bash
# Start N ArduCopter SITL instances: launch_ardupilot.sh N [MANIFEST]
#
# Instance i (0-based) runs with --instance i (short form -I i; every port + 10*i: SERIAL0 on
# TCP 5760+10i, the GCS connects with `--connect NAME=tcp:127.0.0.1:57i0`),
# --sysid from the manifest (default i+1) and --home lat,lon,alt,heading from
# the manifest. Parameters: ardupilot_copter.parm (--defaults).
# Needs ARDUPILOT_DIR (a built checkout: build/sitl/bin/arducopter) or
# ARDUPILOT_SITL_BIN (the arducopter binary).
set -euo pipefail
N=${1:?usage: launch_ardupilot.sh N [MANIFEST]}
MANIFEST=${2:-}
HERE=$(cd "$(dirname "$0")" && pwd)
BIN=${ARDUPILOT_SITL_BIN:-${ARDUPILOT_DIR:?set ARDUPILOT_DIR or ARDUPILOT_SITL_BIN}/build/sitl/bin/arducopter}
info() {  # "SYSID LAT,LON,ALT,HDG" of instance $1 from the manifest
  [ -n "$MANIFEST" ] || return 1
  python3 - "$MANIFEST" "$1" <<'PY'
import sys, yaml
doc = yaml.safe_load(open(sys.argv[1]))
for v in doc["vehicles"].values():
    if v["autopilot"] == "ardupilot" and int(v["instance"]) == int(sys.argv[2]):
        h = v["home"]
        print(v["system_id"], f'{h["lat"]},{h["lon"]},{h["alt"]},{h.get("heading", 0)}'); break
else:
    sys.exit(1)
PY
}
pids=()
trap 'kill "${pids[@]}" 2>/dev/null || true' EXIT INT TERM
for ((i = 0; i < N; i++)); do
  sysid=$((i + 1)); home="47.397742,8.545594,488,0"
  if read -r s h < <(info "$i"); then sysid=$s; home=$h; fi
  work="$PWD/ardupilot_instance_$i"
  mkdir -p "$work"
  ( cd "$work" && "$BIN" --model quad --speedup 1 --instance "$i" --sysid "$sysid" \
      --home "$home" --defaults "$HERE/ardupilot_copter.parm" > "$work/arducopter.log" 2>&1 ) &
  pids+=($!)
  echo "ArduCopter instance $i: SYSID_THISMAV $sysid, SERIAL0 tcp $((5760 + 10 * i)), home $home"
done
wait
