#!/usr/bin/env bash
# Restart every long job that is still under way, each detached in its own scheduler group, each resuming from
# its checkpoints (finished tasks are skipped). Run it first in a session, from the repository root:
#   CAMPAIGN=/work/campaign bash bench/campaign/resume.sh
# The list is the campaign README's "State" table: edit both together when a job is started or finished.
set -u
C=${CAMPAIGN:-/work/campaign}
HERE=$(cd "$(dirname "$0")" && pwd)
running() { pgrep -f "$1" > /dev/null; }
start() {  # NAME SCRIPT LOG: one job, unless a process of it is already running
  if running "bench paper --preset $1"; then echo "$1: already running"; return; fi
  CAMPAIGN=$C setsid nohup bash "$HERE/$2" >> "$C/$3" 2>&1 < /dev/null &
  echo "$1: started ($HERE/$2, log $C/$3)"
}
start mid run-mid.sh paper-mid.log          # issue 16: the paper-mid campaign (autogroup -3)
start antmaze run-antmaze.sh paper-antmaze.log  # issue 13: the AntMaze rows (autogroup 0)
