#!/usr/bin/env bash
# Start N ArduCopter SITL instances: launch_ardupilot.sh N [MANIFEST]
#
# The k-th ArduCopter of MANIFEST (its `instance` k) runs as instance i = FIRST + k
# (FIRST from ARDUPILOT_FIRST_INSTANCE, default 0), i.e.
# with -I i (every port + 10*i: SERIAL0 on TCP 5760+10i, the GCS connects with
# `--connect NAME=tcp:127.0.0.1:57i0`), --sysid from the manifest (default
# i+1; it sets MAV_SYSID) and --home lat,lon,alt,heading from the manifest.
# Parameters: ardupilot_copter.parm (--defaults). Each instance runs in its
# own work directory under WORK (default $PWD): it writes eeprom.bin and logs.
# ArduCopter starts simulating only once a client connects, and its EKF uses
# GPS about 30-40 s later (gcs fly's pre-flight waits for that).
#
# Needs ARDUPILOT_SITL_BIN (the arducopter binary) or ARDUPILOT_DIR (a
# checkout built with ./waf configure --board sitl && ./waf copter).
# Exits non-zero with ArduCopter's own last line if an instance dies or does
# not open its port within ARDUPILOT_START_TIMEOUT s (default 20); stops
# every instance on exit.
set -euo pipefail
N=${1:?usage: launch_ardupilot.sh N [MANIFEST]}
MANIFEST=${2:-}
FIRST=${ARDUPILOT_FIRST_INSTANCE:-0}
WORK=${WORK:-$PWD}
TIMEOUT=${ARDUPILOT_START_TIMEOUT:-20}
HERE=$(cd "$(dirname "$0")" && pwd)
BIN=${ARDUPILOT_SITL_BIN:-${ARDUPILOT_DIR:?set ARDUPILOT_DIR or ARDUPILOT_SITL_BIN}/build/sitl/bin/arducopter}
[ -x "$BIN" ] || { echo "launch_ardupilot.sh: $BIN is not an executable arducopter binary" >&2; exit 2; }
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
cleanup() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT
trap 'exit 130' INT TERM
for ((k = 0; k < N; k++)); do
  i=$((FIRST + k))
  sysid=$((i + 1)); home="47.397742,8.545594,488,0"
  if read -r s h < <(info "$k"); then sysid=$s; home=$h; fi
  work="$WORK/ardupilot_instance_$i"
  mkdir -p "$work"
  ( cd "$work" && exec "$BIN" --model quad --speedup 1 -I "$i" --sysid "$sysid" \
      --home "$home" --defaults "$HERE/ardupilot_copter.parm" < /dev/null > "$work/arducopter.log" 2>&1 ) &
  pids+=($!)
  echo "ArduCopter instance $i: MAV_SYSID $sysid, SERIAL0 tcp $((5760 + 10 * i)), home $home, log $work/arducopter.log"
done
for ((k = 0; k < N; k++)); do
  i=$((FIRST + k)); work="$WORK/ardupilot_instance_$i"; pid=${pids[$k]}
  deadline=$((SECONDS + TIMEOUT))
  until grep -q "SERIAL0 on TCP port $((5760 + 10 * i))" "$work/arducopter.log" 2>/dev/null; do
    if ! kill -0 "$pid" 2>/dev/null || [ $SECONDS -ge $deadline ]; then
      last=$(tail -n 1 "$work/arducopter.log" 2>/dev/null || true)
      echo "launch_ardupilot.sh: ArduCopter instance $i did not come up: ${last:-no output} (log $work/arducopter.log)" >&2
      exit 1
    fi
    sleep 0.2
  done
  echo "ArduCopter instance $i listening on tcp $((5760 + 10 * i))"
done
wait
