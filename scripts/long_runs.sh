#!/usr/bin/env bash
# The long training runs of issue 38 (profile cpu-long, one thread), one benchmark after another,
# carried between sessions in git: a run in progress is packed (train/portable.py) into
# results/runs-in-progress/<benchmark>-<kind>/ every 10 minutes and when it stops; a new machine
# regenerates the data from their seeds and resumes from there.  A run that has ended is listed
# in results/long-runs-ended.txt (its packed folder removed) and skipped.  The log of what ran,
# for how long and where each run stands: results/long-runs.md.
#
#   nohup scripts/long_runs.sh > logs/long-runs.log 2>&1 &      (commit results/runs-in-progress before the session ends)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
QUEUE=${QUEUE:-"rd-exp:feedforward arz:feedforward rd-pt:feedforward rd-pt:recurrent"}
CARRY=results/runs-in-progress
ENDED=results/long-runs-ended.txt
PACK_EVERY_S=${PACK_EVERY_S:-600}
mkdir -p data runs logs "$CARRY"
touch "$ENDED"
for item in $QUEUE; do
  b=${item%%:*} k=${item##*:} name=${item%%:*}-${item##*:} run=runs/long-${item%%:*}-${item##*:}
  grep -qx "$name" "$ENDED" && continue
  [ -f data/$b-train.npz ] || $BIN/observer-sim generate $b --n 1000 --seed 1 --out data/$b-train.npz
  [ -f data/$b-test.npz ] || $BIN/observer-sim generate $b --n 100 --seed 2 --out data/$b-test.npz
  state=$($BIN/python -m train.run state $run)
  if [ $state = new ] && [ -f $CARRY/$name/checkpoint-packed.pt ]; then
    $BIN/python -m train.portable unpack $CARRY/$name $run
    state=resume
  fi
  [ $state = done ] && continue
  echo "$(date -u +%FT%TZ) $name: $state" >&2
  $BIN/observer-train fit $b --model $k --profile cpu-long --threads 1 --train data/$b-train.npz \
    --test data/$b-test.npz --out $run $([ $state = resume ] && echo --resume) >> logs/long-$name.log 2>&1 &
  pid=$!
  trap 'kill $pid 2>/dev/null; wait $pid 2>/dev/null; $BIN/python -m train.portable pack $run $CARRY/$name; exit 130' INT TERM
  while kill -0 $pid 2>/dev/null; do
    for _ in $(seq $PACK_EVERY_S); do kill -0 $pid 2>/dev/null || break; sleep 1; done
    [ -f $run/checkpoint.pt ] && $BIN/python -m train.portable pack $run $CARRY/$name > /dev/null
  done
  wait $pid
  trap - INT TERM
  if [ "$($BIN/python -m train.run state $run)" = done ]; then
    $BIN/observer-train evaluate $run --test data/$b-test.npz > logs/long-$name-eval.txt
    echo "$name" >> "$ENDED"
    rm -rf "$CARRY/$name"
    echo "$(date -u +%FT%TZ) $name: ended (logs/long-$name-eval.txt)" >&2
  fi
done
