#!/usr/bin/env bash
# Regenerate the data, train every observer with the cpu profile (two fits at a time, one
# thread each), evaluate, write results/ and the model zoo.  Hours on a 2-core machine.
# Resumable: finished runs are skipped, interrupted ones continue from their checkpoint.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${VENV:-.venv}/bin
BENCHES=${BENCHES:-"rd-exp rd-pt arz"}
KINDS=${KINDS:-"feedforward recurrent lstm"}
mkdir -p data runs
for b in $BENCHES; do
  [ -f data/$b-train.npz ] || $BIN/observer-sim generate $b --n 1000 --seed 1 --out data/$b-train.npz
  [ -f data/$b-test.npz ] || $BIN/observer-sim generate $b --n 100 --seed 2 --out data/$b-test.npz
done
fit_one() {
  local b=$1 k=$2 run=runs/$1-$2 resume="" state
  state=$($BIN/python -m train.run state $run)  # done / resume / new: train.run owns the file names
  [ $state = done ] && return 0
  [ $state = resume ] && resume=--resume
  # the cpu profile is the shipped runs' recipe, per benchmark and kind (train/config.py)
  $BIN/observer-train fit $b --model $k --profile cpu --train data/$b-train.npz --test data/$b-test.npz \
    --out $run $resume > $run.log 2>&1
}
export -f fit_one
export BIN
for b in $BENCHES; do for k in $KINDS; do echo "$b $k"; done; done | xargs -P 2 -L 1 bash -c 'fit_one $0 $1'
for b in $BENCHES; do for k in $KINDS; do
  $BIN/observer-train evaluate runs/$b-$k --test data/$b-test.npz
done; done
$BIN/observer-train report runs/{rd-exp,rd-pt,arz}-{feedforward,recurrent,lstm}/
# Windowed chaining: feed-forward models with a third of the horizon as their window, trained
# on data that starts from random initial estimates, chained over 3 windows of held-out data.
# Epochs as in the committed runs, chosen so that the cosine schedule ends inside 16 minutes.
declare -A WINDOW=([rd-exp]=33 [rd-pt]=33 [arz]=40) EPOCHS=([rd-exp]=5 [rd-pt]=8 [arz]=6)
for b in $BENCHES; do
  w=${WINDOW[$b]} run=runs/$b-feedforward-w${WINDOW[$b]}
  [ -f data/$b-rie-train.npz ] || $BIN/observer-sim generate $b --n 1000 --seed 3 --random-initial-estimate --out data/$b-rie-train.npz
  [ -f data/$b-rie-test.npz ] || $BIN/observer-sim generate $b --n 100 --seed 4 --random-initial-estimate --out data/$b-rie-test.npz
  state=$($BIN/python -m train.run state $run)
  [ $state = done ] || $BIN/observer-train fit $b --model feedforward --profile cpu --window $w --epochs ${EPOCHS[$b]} --max-minutes 16 \
    --train data/$b-rie-train.npz --test data/$b-rie-test.npz --out $run $([ $state = resume ] && echo --resume) > $run.log 2>&1
  $BIN/observer-train evaluate $run --test data/$b-rie-test.npz
  cp $($BIN/python -m train.run path $run eval) results/$b-feedforward-window$w-chaining.json
  cp $($BIN/python -m train.run path $run curve) results/$b-feedforward-window$w-curve.png
done
$BIN/python -m export.zoo
# The Pareto study's smaller models (README "Speed: as small as accuracy allows"), the same
# sizes and epochs as the committed runs, then its table (results/pareto.*): the fast
# variants it picks are exported with `python -m export.zoo --fast BENCH=RUN_DIR`.
BENCHES="rd-exp rd-pt arz" SIZES=w16-m8-l4-h64 EPOCHS=20 scripts/train_pareto.sh
BENCHES=arz SIZES="w16-m16-l4-h128 w16-m16-l3-h64 w16-m16-l4-h64" EPOCHS=30 scripts/train_pareto.sh
BENCHES="rd-exp rd-pt" SIZES=w12-m8-l3-h32 EPOCHS=20 scripts/train_pareto.sh
KIND=feedforward BENCHES="rd-exp rd-pt" SIZES=w8-m6-l3-h32 EPOCHS=60 scripts/train_pareto.sh
KIND=feedforward BENCHES=arz SIZES=w12-m8-l4-h64 EPOCHS=28 scripts/train_pareto.sh
$BIN/python benchmarks/pareto.py
# int8 / fp16 variants of every shipped model (results/quantize.json), and the run-time
# assurance study's thresholds and fault scenarios (results/monitor.json)
$BIN/python benchmarks/quantize.py
$BIN/python benchmarks/monitor.py
# The closed-loop observers (docs/closed-loop.md): data under the PDE-observer feedback plus a
# probing input and under the probing input alone, scale-equivariant recurrent models, the
# epochs and budgets of the shipped runs (two fits at a time on this machine).
declare -A SEED=([rd-exp]=31 [rd-pt]=41) CEPOCHS=([rd-exp]=18 [rd-pt]=20) CMIN=([rd-exp]=50 [rd-pt]=55)
for b in rd-exp rd-pt; do
  s=${SEED[$b]} run=runs/$b-recurrent-control
  [ -f data/$b-control-train.npz ] || { $BIN/observer-sim generate $b --n 700 --seed $s --control pde --out data/$b-control-pde.npz
    $BIN/observer-sim generate $b --n 300 --seed $((s + 1)) --control open --out data/$b-control-open.npz
    $BIN/observer-sim merge data/$b-control-pde.npz data/$b-control-open.npz --out data/$b-control-train.npz; }
  [ -f data/$b-control-test.npz ] || $BIN/observer-sim generate $b --n 100 --seed $((s + 2)) --control pde --out data/$b-control-test.npz
  state=$($BIN/python -m train.run state $run)
  [ $state = done ] || $BIN/observer-train fit $b --model recurrent --profile cpu --homogeneous --epochs ${CEPOCHS[$b]} \
    --max-minutes ${CMIN[$b]} --train data/$b-control-train.npz --test data/$b-control-test.npz --out $run \
    $([ $state = resume ] && echo --resume) > $run.log 2>&1
  $BIN/observer-train evaluate $run --test data/$b-control-test.npz
done
# rd-exp's shipped model is a DAgger fine-tune of that fit: the fit's own closed loop (600 windows
# at random offsets into 3 s loops, labelled by the PDE observer), merged with its training data
first=runs/rd-exp-recurrent-control run=runs/rd-exp-recurrent-control-dagger
[ -f data/rd-exp-control-dagger.npz ] || { $BIN/export-onnx $first --out $first.onnx
  $BIN/observer-sim generate rd-exp --n 600 --seed 34 --control neural --model $first.onnx --out data/rd-exp-control-neural.npz
  $BIN/observer-sim generate rd-exp --n 100 --seed 35 --control neural --model $first.onnx --out data/rd-exp-control-neural-test.npz
  $BIN/observer-sim merge data/rd-exp-control-train.npz data/rd-exp-control-neural.npz --out data/rd-exp-control-dagger.npz; }
state=$($BIN/python -m train.run state $run)
[ $state = done ] || $BIN/observer-train fit rd-exp --model recurrent --homogeneous --resume-from $first --lr 3e-4 \
  --rollout 9 --epochs 12 --max-minutes 45 --train data/rd-exp-control-dagger.npz --test data/rd-exp-control-test.npz \
  --out $run $([ $state = resume ] && echo --resume) > $run.log 2>&1
$BIN/observer-train evaluate $run --test data/rd-exp-control-test.npz
# rd-pt's: its first fit trained on for 20 more epochs at lr 3e-4 (rollouts from 6 frames)
pt=runs/rd-pt-recurrent-control-ft state=$($BIN/python -m train.run state runs/rd-pt-recurrent-control-ft)
[ $state = done ] || $BIN/observer-train fit rd-pt --model recurrent --homogeneous --resume-from runs/rd-pt-recurrent-control \
  --lr 3e-4 --rollout 6 --epochs 20 --max-minutes 45 --train data/rd-pt-control-train.npz --test data/rd-pt-control-test.npz \
  --out $pt $([ $state = resume ] && echo --resume) > $pt.log 2>&1
$BIN/observer-train evaluate $pt --test data/rd-pt-control-test.npz
# and 20 more at lr 1.5e-4 (rollouts from 10 frames)
pt2=runs/rd-pt-recurrent-control-ft2 state=$($BIN/python -m train.run state runs/rd-pt-recurrent-control-ft2)
[ $state = done ] || $BIN/observer-train fit rd-pt --model recurrent --homogeneous --resume-from $pt \
  --lr 1.5e-4 --rollout 10 --epochs 20 --max-minutes 20 --train data/rd-pt-control-train.npz --test data/rd-pt-control-test.npz \
  --out $pt2 $([ $state = resume ] && echo --resume) > $pt2.log 2>&1
$BIN/observer-train evaluate $pt2 --test data/rd-pt-control-test.npz
$BIN/python -m export.zoo --kinds "" --control rd-exp=$run --control rd-pt=$pt2
$BIN/python benchmarks/closed_loop.py
# Parameter-varying plants (docs/parameter-varying.md): the neural gains (4,000 kernel solves, the
# 250 epochs), the observer conditioned on lam (40 epochs, 40 minutes), the studies.
[ -f data/rd-var-train.npz ] || $BIN/observer-sim generate rd-var --n 1500 --seed 51 --out data/rd-var-train.npz
[ -f data/rd-var-test.npz ] || $BIN/observer-sim generate rd-var --n 200 --seed 52 --out data/rd-var-test.npz
state=$($BIN/python -m train.run state runs/rd-var-gains)
[ $state = done ] || $BIN/observer-train gains --out runs/rd-var-gains --epochs 250 --max-minutes 30 \
  $([ $state = resume ] && echo --resume) > runs/rd-var-gains.log 2>&1
$BIN/export-onnx runs/rd-var-gains --out edge_runtime/models/gains/rd-var-gains.onnx
state=$($BIN/python -m train.run state runs/rd-var-recurrent)
[ $state = done ] || $BIN/observer-train fit rd-var --model recurrent --profile cpu --homogeneous --width 12 --modes 8 \
  --layers 3 --head 32 --epochs 40 --max-minutes 45 --train data/rd-var-train.npz --test data/rd-var-test.npz --out runs/rd-var-recurrent \
  $([ $state = resume ] && echo --resume) > runs/rd-var-recurrent.log 2>&1
$BIN/observer-train evaluate runs/rd-var-recurrent --test data/rd-var-test.npz
$BIN/python -m export.zoo --benchmarks rd-var --kinds recurrent
[ -f data/rd-var-fleet.npz ] || $BIN/observer-sim generate rd-var --n 1000 --seed 2301 --out data/rd-var-fleet.npz
[ -f data/rd-var-fleet-drift.npz ] || $BIN/observer-sim generate rd-var --n 200 --seed 2302 --param drift=1.0 \
  --param drift_every=10 --out data/rd-var-fleet-drift.npz
$BIN/python benchmarks/param_varying.py
$BIN/python benchmarks/param_fleet.py
# The heterogeneous traffic fleet (docs/parameter-varying.md, "arz-var"): roads with their own rho*,
# v*, tau; the observer conditioned on them (the -fast size, 30 epochs, about 30 minutes on one core)
[ -f data/arz-var-train.npz ] || $BIN/observer-sim generate arz-var --n 1000 --seed 1 --out data/arz-var-train.npz
[ -f data/arz-var-test.npz ] || $BIN/observer-sim generate arz-var --n 100 --seed 2 --out data/arz-var-test.npz
state=$($BIN/python -m train.run state runs/arz-var-recurrent)
[ $state = done ] || $BIN/observer-train fit arz-var --model recurrent --profile cpu --width 16 --modes 16 --layers 3 \
  --head 64 --epochs 30 --max-minutes 75 --train data/arz-var-train.npz --test data/arz-var-test.npz --out runs/arz-var-recurrent \
  $([ $state = resume ] && echo --resume) > runs/arz-var-recurrent.log 2>&1
$BIN/observer-train evaluate runs/arz-var-recurrent --test data/arz-var-test.npz
# ... then 12 epochs more on those roads and 800 ramp-metered ones in closed loop (docs/closed-loop.md)
for s in 61 62; do
  [ -f data/arz-var-metered-$s.npz ] || $BIN/observer-sim generate arz-var --control pde --n 400 --seed $s --out data/arz-var-metered-$s.npz
done
[ -f data/arz-var-metered-test.npz ] || $BIN/observer-sim generate arz-var --control pde --n 100 --seed 63 --out data/arz-var-metered-test.npz
[ -f data/arz-var-mixed-train.npz ] || $BIN/observer-sim merge data/arz-var-train.npz data/arz-var-metered-61.npz \
  data/arz-var-metered-62.npz --out data/arz-var-mixed-train.npz
state=$($BIN/python -m train.run state runs/arz-var-recurrent-metered)
[ $state = done ] || $BIN/observer-train fit arz-var --model recurrent --profile cpu --resume-from runs/arz-var-recurrent \
  --lr 3e-4 --rollout 8 --epochs 12 --max-minutes 25 --train data/arz-var-mixed-train.npz --test data/arz-var-test.npz \
  --out runs/arz-var-recurrent-metered $([ $state = resume ] && echo --resume) > runs/arz-var-recurrent-metered.log 2>&1
$BIN/observer-train evaluate runs/arz-var-recurrent-metered --test data/arz-var-test.npz
$BIN/export-onnx runs/arz-var-recurrent-metered --out edge_runtime/models/arz-var-recurrent.onnx --verify data/arz-var-test.npz
$BIN/python -m export.zoo --benchmarks arz-var --kinds ""
$BIN/python benchmarks/param_fleet.py --benchmark arz-var
# arz outlet ramp metering (docs/closed-loop.md): the minimum-time law's study
$BIN/python benchmarks/ramp_metering.py
