#!/usr/bin/env bash
# Trains the default model (models/default) on the full benchmark world, in the phases it was
# trained in: imitation learning only, seed 0; phases 1-5 on the 10 200 training episodes, one
# CPU thread (about four hours on one core), phases 6-8 on train + the augmented paths, two
# threads (about four more hours on a shared 2-core machine), phase 9 on train + a file of
# 231 180 augmented paths, two threads (about 1.5 hours), phase 10 on the same file at 70%
# augmented (about 1.4 hours), phase 11 on eight re-laid variants of the training houses as
# well (about 1.2 hours), phase 12 on those alone (about 15 minutes), phase 13 on 24 new
# re-laid variants alone (about 1.7 hours), phase 14 on 16 more (about 1.3 hours), phase 15 on
# 16 more again (about 35 minutes on a faster machine), then the weight average of phase 14's
# model and phase 15's pick and last checkpoint; phase 16 on that average and 16 more variants
# (about 35 minutes), then the average of it and phase 16's pick and last checkpoint; phase 17 on
# that and 8 more variants and 8 mirrored ones (about 36 minutes), then the average of it and
# phase 17's pick and last checkpoint, which ships.
# Usage: crates/vln-train/scripts/train-default.sh [OUT]   (default OUT: .cache/default-model)
#
# Every phase resumes the previous one's last/ checkpoint (phases 6 and 9-16: the best model
# so far, OUT). --stop-after ends a phase where the
# original run was stopped (the schedule still spans its --iterations); --fresh-optimizer
# starts AdamW's moments from zero on resume, as they did when the shipped model was trained
# (the checkpoints of the time did not keep them). The best checkpoint by val_seen SPL (phases 11-14:
# val_relayout SPL) ends up in OUT (the trainer state carries the best score across resumes; when phases 1-5 were first
# run the trainer picked on val_unseen, which chose the same iteration 10000 checkpoint).
set -euo pipefail
cd "$(dirname "$0")/../../.."
BIN=target/release/vln-train
cargo build --release -p vln-train >/dev/null
OUT=${1:-.cache/default-model}
RUNS=${DEFAULT_RUNS_DIR:-.cache/runs/default}
TAGS=(--seed 0 --name grvln-bert-default --no-progress --log-every 100)
COMMON=(--out "$OUT" "${TAGS[@]}")
phase() { # number, flags...
  local n=$1; shift
  echo "== phase $n: $BIN train $* ${COMMON[*]}" >&2
  "$BIN" train --run-dir "$RUNS/phase$n" "${COMMON[@]}" "$@" 2> >(tee "$RUNS/phase$n.log" >&2)
}
mkdir -p "$RUNS"
# 1: batch 32, stopped after iteration 200 of a 700-iteration schedule.
phase 1 --iterations 700 --stop-after 200 --batch-size 32 --lr 5e-4 --warmup 30 \
  --eval-every 100 --feature-dropout 0.3 --il-feedback mixed
# 2: batch 8 (four times the updates per episode learnt faster), to 2400.
phase 2 --resume "$RUNS/phase1/last" --fresh-optimizer --iterations 2400 --batch-size 8 \
  --lr 5e-4 --warmup 20 --schedule cosine --eval-every 300 --feature-dropout 0.3 \
  --il-feedback mixed
# 3: the CLI defaults (batch 32, lr 3e-4 cosine, feature dropout 0.4), stopped at 2500.
phase 3 --resume "$RUNS/phase2/last" --fresh-optimizer --iterations 3900 --stop-after 2500 \
  --eval-every 500
# 4: phase 2's settings over a 12500-iteration cosine, stopped at 5600.
phase 4 --resume "$RUNS/phase3/last" --fresh-optimizer --iterations 12500 --stop-after 5600 \
  --batch-size 8 --lr 5e-4 --warmup 20 --schedule cosine --eval-every 800 \
  --feature-dropout 0.3 --il-feedback mixed
# 5: the same settings, the cosine shortened to end at 10000 (annealed to a tenth of the peak).
phase 5 --resume "$RUNS/phase4/last" --fresh-optimizer --iterations 10000 --batch-size 8 \
  --lr 5e-4 --warmup 20 --schedule cosine --eval-every 800 --feature-dropout 0.3 \
  --il-feedback mixed
# 6: the best model so far (a model folder: the counter starts at 0), on the training episodes
# and the benchmark's augmented paths (R2R_train_aug.json, 20000 paths, written with the world)
# half and half, two threads, batch 16.
phase 6 --resume "$OUT" --fresh-optimizer --train-files train,train_aug --aug-ratio 0.5 \
  --threads 2 --iterations 5000 --batch-size 16 --lr 5e-4 --warmup 50 --schedule cosine \
  --eval-every 500 --feature-dropout 0.3 --il-feedback mixed
# 7-8: phase 6's last checkpoint on a four times larger augmented file (80000 paths in the
# training houses: R2R_train_aug80k.json, laid by the generator with --aug-paths 80000 and
# copied beside the standard splits), a second cosine at a lower peak; phase 7 stopped at 5500
# of an 11000-iteration schedule, phase 8 shortened it to end at 8000.
crates/vln-train/scripts/aug80k.sh "$RUNS/aug80k-world"
AUG80K=(--train-files train,train_aug80k --aug-ratio 0.5 --threads 2 --batch-size 16 --lr 4e-4
  --warmup 50 --schedule cosine --eval-every 500 --feature-dropout 0.3 --il-feedback mixed)
phase 7 --resume "$RUNS/phase6/last" --iterations 11000 --stop-after 5500 "${AUG80K[@]}"
phase 8 --resume "$RUNS/phase7/last" --iterations 8000 "${AUG80K[@]}"
# 9: the best model so far on a file of as many distinct augmented paths as the training houses
# hold (--aug-paths 240000 gives 231 180: R2R_train_aug240k.json, 693 540 instructions), a
# third cosine from a lower peak, fresh optimizer.
crates/vln-train/scripts/aug-paths.sh "$RUNS/aug240k-world" 240000 train_aug240k
phase 9 --resume "$OUT" --fresh-optimizer --train-files train,train_aug240k --aug-ratio 0.5 \
  --threads 2 --iterations 6000 --batch-size 16 --lr 3e-4 --warmup 50 --schedule cosine \
  --eval-every 500 --feature-dropout 0.3 --il-feedback mixed
# 10: the best model so far on the same file at 70% augmented (11 of each 16), the CLI's
# feature dropout 0.4, a fourth cosine from a lower peak, fresh optimizer.
phase 10 --resume "$OUT" --fresh-optimizer --train-files train,train_aug240k --aug-ratio 0.7 \
  --threads 2 --iterations 5000 --batch-size 16 --lr 2e-4 --warmup 50 --schedule cosine \
  --eval-every 500 --feature-dropout 0.4 --il-feedback mixed
# 11: re-laid houses (vln-client benchmark relayout: the 61 training scans' graphs with new
# rooms, objects, doors, decor and noise): eight variants of 45 000 paths pooled with the
# 231 180 augmented paths, 13 of each 16 from the pool, a fifth cosine, and the checkpoint
# picked on a held-out variant (val_relayout: variant 999, 300 paths) instead of val_seen.
BENCH=${VLN_BENCHMARK_DIR:-.cache}/benchmark
cargo build --release -p vln-client >/dev/null
relaid() { # first last paths: lays the missing variants, prints their split names joined by ','
  local k names=()
  for k in $(seq "$1" "$2"); do
    [ -f "$BENCH/R2R_train_relayout$k.json" ] ||
      target/release/vln-client benchmark relayout --variant "$k" --paths "$3" --out "$BENCH" >&2
    names+=("train_relayout$k")
  done
  (IFS=,; echo "${names[*]}")
}
heldout() { # variant name: lays a 300-path held-out split once
  [ -f "$BENCH/R2R_$2.json" ] ||
    target/release/vln-client benchmark relayout --variant "$1" --paths 300 --name "$2" \
      --out "$BENCH" >&2
}
RELAID=$(relaid 1 8 45000)
heldout 999 val_relayout
phase 11 --resume "$OUT" --fresh-optimizer --train-files "train,train_aug240k,$RELAID" \
  --aug-ratio 0.8 --selection-split val_relayout --threads 2 --iterations 5500 --batch-size 16 \
  --lr 2.5e-4 --warmup 50 --schedule cosine --eval-every 500 --feature-dropout 0.4 \
  --il-feedback mixed
# 12: the best model so far on the eight re-laid files alone (all 16 of each batch), a short
# cosine from a low peak, fresh optimizer, the same selection.
phase 12 --resume "$OUT" --fresh-optimizer --train-files "train,$RELAID" --aug-ratio 1.0 \
  --selection-split val_relayout --threads 2 --iterations 1200 --batch-size 16 --lr 5e-5 \
  --warmup 20 --schedule cosine --eval-every 300 --feature-dropout 0.4 --il-feedback mixed
# 13: the best model so far on 24 new re-laid variants (K = 9..32, 10 000 paths each: more
# layouts, fewer paths per layout) alone, a sixth cosine from a middle peak, fresh optimizer,
# the same selection.
RELAID13=$(relaid 9 32 10000)
phase 13 --resume "$OUT" --fresh-optimizer --train-files "train,$RELAID13" --aug-ratio 1.0 \
  --selection-split val_relayout --threads 2 --iterations 5000 --batch-size 16 --lr 1.5e-4 \
  --warmup 50 --schedule cosine --eval-every 500 --feature-dropout 0.4 --il-feedback mixed
# A second held-out variant, never picked on, compared phase 13's pick with phase 12's (the
# README's phase 13 section): it shipped because it was ahead there.
heldout 998 val_relayout2
# 14: the best model so far on 16 more new variants (K = 33..48, 10 000 paths each; 18 GB of
# stores), a seventh, shorter cosine from a slightly lower peak, fresh optimizer, the same
# selection.
# A third held-out variant (val_relayout3), made before phase 14 ended and never picked on,
# decided between phase 14's pick and phase 13's (the README's phase 14 section).
RELAID14=$(relaid 33 48 10000)
heldout 997 val_relayout3
phase 14 --resume "$OUT" --fresh-optimizer --train-files "train,$RELAID14" --aug-ratio 1.0 \
  --selection-split val_relayout --threads 2 --iterations 4000 --batch-size 16 --lr 1.2e-4 \
  --warmup 50 --schedule cosine --eval-every 500 --feature-dropout 0.4 --il-feedback mixed
# Phases 15-16 train beside OUT (into $RUNS/phaseN/model-out, last/ beside it) from the model in
# OUT, with the same flags; average_into_out() then makes the mean of OUT and the phase's pick
# and last checkpoint, compares it with OUT on a held-out split, and copies it into OUT (the
# step the rules below kept; the README's phase 15 and 16 sections).
RELAID_FLAGS=(--resume "$OUT" --fresh-optimizer --aug-ratio 1.0 --selection-split val_relayout
  --threads 2 --iterations 3500 --batch-size 16 --lr 1e-4 --warmup 50 --schedule cosine
  --eval-every 500 --feature-dropout 0.4 --il-feedback mixed)
aside() { # number, flags...
  local n=$1; shift
  echo "== phase $n (into $RUNS/phase$n/model-out): $BIN train $*" >&2
  "$BIN" train --run-dir "$RUNS/phase$n" --out "$RUNS/phase$n/model-out" "${TAGS[@]}" "$@" \
    2> >(tee "$RUNS/phase$n.log" >&2)
}
average_into_out() { # phase number, held-out split
  local dir=$RUNS/phase$1-average
  "$BIN" average --model "$OUT" --model "$RUNS/phase$1/model-out" --model "$RUNS/phase$1/last" \
    --out "$dir"
  "$BIN" compare --model "$dir" --against "$OUT" --split "$2"
  cp "$dir"/config.json "$dir"/model.safetensors "$dir"/tokenizer.json "$dir"/metadata.json "$OUT"/
}
# 15: the best model so far on 16 more new variants (K = 49..64, 10 000 paths each), an eighth,
# shorter cosine from a lower peak, fresh optimizer, the same selection, into its own folder.
# The rule, written before it ran: phase 15's pick ships if its SPL on a fifth held-out variant
# (val_relayout5, made before the run, never picked on) is at least phase 14's; val_unseen
# plays no part. It was not (the README's phase 15 section), so OUT keeps phase 14's model.
heldout 995 val_relayout5
RELAID15=$(relaid 49 64 10000)
aside 15 --train-files "train,$RELAID15" "${RELAID_FLAGS[@]}"
# The soup: the uniform weight average of phase 14's model, phase 15's pick and phase 15's last
# checkpoint (one start, one lineage). The rule, written before the soup was evaluated on
# anything: it ships if its SPL on a sixth held-out variant (val_relayout6, made after phase 15
# and used for nothing else) is at least phase 14's; val_unseen plays no part. It was ahead
# there, so the soup became the default model.
heldout 994 val_relayout6
average_into_out 15 val_relayout6
# 16: the soup on 16 more new variants (K = 65..80), phase 15's settings, into its own folder;
# the candidate is the average of the soup, phase 16's pick and phase 16's last checkpoint (phase
# 16's pick alone is not one). The rule, written before phase 16 ran: that average ships if its
# SPL on a seventh held-out variant (val_relayout7, made before the run, used for nothing else)
# is at least the soup's; val_unseen plays no part. It was not behind there (SPL 0.784 against
# 0.782), so it is the default model.
heldout 993 val_relayout7
RELAID16=$(relaid 65 80 10000)
aside 16 --train-files "train,$RELAID16" "${RELAID_FLAGS[@]}"
average_into_out 16 val_relayout7
# 17: the same step on new floor plans: 8 new plain variants (K = 81..88) and 8 mirrored ones
# (`benchmark relayout --mirror`: the training graphs' mirror images, left and right swapped,
# scan ids <scan>~m<K>, K = 81..88), phase 16's settings, into its own folder; the candidate is
# the average of OUT, phase 17's pick and its last checkpoint. The rule, written before phase
# 17 ran: that average ships if its SPL on an eighth held-out variant (val_relayout8, plain,
# made before the run, used for nothing else) is at least OUT's; val_unseen plays no part. It
# was ahead there (SPL 0.774 against 0.761), so it is the default model.
mirrored() { # first last paths: lays the missing mirrored variants, prints their split names
  local k names=()
  for k in $(seq "$1" "$2"); do
    [ -f "$BENCH/R2R_train_mirror$k.json" ] ||
      target/release/vln-client benchmark relayout --mirror --variant "$k" --paths "$3" \
        --out "$BENCH" >&2
    names+=("train_mirror$k")
  done
  (IFS=,; echo "${names[*]}")
}
heldout 992 val_relayout8
RELAID17="$(relaid 81 88 10000),$(mirrored 81 88 10000)"
aside 17 --train-files "train,$RELAID17" "${RELAID_FLAGS[@]}"
average_into_out 17 val_relayout8
for split in val_relayout8 val_relayout7 val_relayout6 val_relayout5 val_relayout3 val_relayout2 val_seen \
  val_relayout val_unseen; do
  "$BIN" eval --model "$OUT" --split "$split"
done
