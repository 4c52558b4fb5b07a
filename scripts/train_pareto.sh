#!/usr/bin/env bash
# Train the smaller observers of the Pareto study (README "Speed: as small as
# accuracy allows"), one after another on one thread, resumable: finished runs are skipped,
# interrupted ones continue from their checkpoint.  Runs land in runs/pareto/.
#   SIZES="w16-m8-l4-h64 w12-m8-l3-h32" BENCHES="arz rd-exp rd-pt" EPOCHS=20 [KIND=feedforward] scripts/train_pareto.sh
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
BENCHES=${BENCHES:-"arz rd-exp rd-pt"}
SIZES=${SIZES:-"w16-m8-l4-h64 w12-m8-l3-h32"}
EPOCHS=${EPOCHS:-20}
KIND=${KIND:-recurrent}
mkdir -p data runs/pareto
for s in $SIZES; do for b in $BENCHES; do
  [ -f data/$b-train.npz ] || $BIN/observer-sim generate $b --n 1000 --seed 1 --out data/$b-train.npz
  [ -f data/$b-test.npz ] || $BIN/observer-sim generate $b --n 100 --seed 2 --out data/$b-test.npz
  IFS=- read -r w m l h <<< "$s"
  run=runs/pareto/$b-$KIND-$s
  state=$($BIN/python -m train.run state $run)
  if [ $state != done ]; then
    $BIN/observer-train fit $b --model $KIND --profile cpu --width ${w#w} --modes ${m#m} --layers ${l#l} \
      --head ${h#h} --epochs $EPOCHS --max-minutes 600 --train data/$b-train.npz --test data/$b-test.npz \
      --out $run $([ $state = resume ] && echo --resume) >> $run.log 2>&1
  fi
  [ -f $($BIN/python -m train.run path $run eval) ] || $BIN/observer-train evaluate $run --test data/$b-test.npz > /dev/null
done; done
