# Sourced by the training experiments, after they set $out: the release binary in $bin (BIN=...),
# the FAUST folder in $data (DATA=...), the --cache arguments in cache (CACHE=dir reuses
# preprocessed shapes), the shipped model's training set (FAUST people 0-7, registrations 000-079
# and remeshed 000-069) in train_set, its validation set (remeshed person 7) in val_set, the same
# training set without person 7 in train_set_without_7; makes $out.
bin=${BIN:-target/release/heatcorr}
data=${DATA:-../shared/data/faust}
cache=()
[ -n "${CACHE:-}" ] && cache=(--cache "$CACHE")
train_set=()
for i in $(seq -f %03g 0 79); do train_set+=("$data/registrations/tr_reg_$i.off"); done
for i in $(seq -f %03g 0 69); do train_set+=("$data/remeshed_5k/tr_reg_$i.off"); done
val_set=()
for i in $(seq -f %03g 70 79); do val_set+=("$data/remeshed_5k/tr_reg_$i.off"); done
# the person-held-out split (issue 34): people 0-6 only (registrations and remeshed 000-069), so
# that val_set (person 7) is a person the model has not seen
train_set_without_7=()
for i in $(seq -f %03g 0 69); do train_set_without_7+=("$data/registrations/tr_reg_$i.off"); done
for i in $(seq -f %03g 0 69); do train_set_without_7+=("$data/remeshed_5k/tr_reg_$i.off"); done
mkdir -p "$out"
