#!/usr/bin/env bash
# The deployment demo of docs/deploy.md: a trained checkpoint on the synthetic dataset's
# very-late test days (a season the quick experiment's Early split never trains on), before and
# after adapting on 5 labelled images of each day with `furrow predict --adapt`. For each day:
# labels.csv files written from the dataset's v2 annotations in the documented format, the 5
# adaptation images (the day's first five) and the 15 others (the held-out images, predicted
# and scored before and after). Prints the metric per day and the mean over days.
#
#   scripts/deploy_demo.sh [CHECKPOINT] [OUT]
#     CHECKPOINT  default runs/quick/maml++/best.safetensors
#     OUT         default bench-out/deploy-demo
#   FURROW=path/to/furrow (default target/release/furrow), FURROW_CACHE (default ~/.cache/furrow),
#   SHEET=path/to/contact_sheet (default target/release/examples/contact_sheet: cargo build
#   --release --example contact_sheet) for OUT/verylate-before-after.png (docs/deploy/).
set -euo pipefail
cd "$(dirname "$0")/.."
ck=${1:-runs/quick/maml++/best.safetensors}
out=${2:-bench-out/deploy-demo}
furrow=${FURROW:-target/release/furrow}
sheet=${SHEET:-target/release/examples/contact_sheet}
data=${FURROW_CACHE:-$HOME/.cache/furrow}/synth-seed0-320x224-20perday-58days-ss2
ann=$data/test/v2_annotations_test.csv
[[ -f $ck ]] || { echo "no checkpoint $ck (run furrow experiment --preset quick first)" >&2; exit 1; }
[[ -f $ann ]] || { echo "no synthetic dataset at $data (furrow experiment renders it)" >&2; exit 1; }
mkdir -p "$out"
out=$(cd "$out" && pwd)

# labels.csv rows (image_name, vp, ll, lr at the 320x224 size) for one day's images, from the
# v2 columns: VP and the left and right bottom intercepts.
labels() { # day first last dir
    awk -F, -v day="$1" -v first="$2" -v last="$3" '
        NR == 1 { for (i = 1; i <= NF; i++) c[$i] = i
                  print "image_name,vp,ll,lr,image_width,image_height"; next }
        $c["collection_name"] == day {
            n = $c["image_name"]; sub(/\.jpg$/, "", n); n += 0
            if (n < first || n > last) next
            printf "%s,\"(%s, %s)\",\"(%s, %s)\",\"(%s, %s)\",320,224\n", $c["image_name"],
                $c["X_VAN_Cords"], $c["Y_VAN_Cords"], $c["Xlbottom_intercept"],
                $c["Ylbottom_intercept"], $c["Xrbottom_intercept"], $c["Yrbottom_intercept"] }
    ' "$ann" > "$4/labels.csv"
    tail -n +2 "$4/labels.csv" | cut -d, -f1 | while read -r f; do
        ln -sf "$data/test/$1/$f" "$4/$f"
    done
}

metric() { sed -n 's/.*"metric_mean": \([0-9.]*\).*/\1/p' "$1/summary.json"; }

printf '| day | metric before | metric after | adaptation loss before -> after |\n|---|---:|---:|---|\n'
sum_b=0 sum_a=0 n=0
for day in verylate-test-00 verylate-test-01 verylate-test-02; do
    d=$out/$day
    rm -rf "$d"
    mkdir -p "$d/adapt" "$d/held-out"
    labels "$day" 0 4 "$d/adapt"
    labels "$day" 5 999 "$d/held-out"
    "$furrow" predict --checkpoint "$ck" "$d/held-out" --out "$d/before" \
        > /dev/null 2> "$d/before.log"
    "$furrow" predict --checkpoint "$ck" --adapt "$d/adapt" "$d/held-out" --out "$d/after" \
        > /dev/null 2> "$d/after.log"
    b=$(metric "$d/before") a=$(metric "$d/after")
    loss=$(sed -n 's/.*: loss \([0-9.]* -> [0-9.]*\).*/\1/p' "$d/after.log")
    printf '| %s | %.2f | %.2f | %s |\n' "$day" "$b" "$a" "$loss"
    sum_b=$(echo "$sum_b + $b" | bc -l) sum_a=$(echo "$sum_a + $a" | bc -l) n=$((n + 1))
done
printf '| mean | %.2f | %.2f | |\n' "$(echo "$sum_b / $n" | bc -l)" "$(echo "$sum_a / $n" | bc -l)"
echo "overlays: $out/<day>/{before,after}/overlays/"
# One held-out image per day: the base model (top row), adapted (bottom row).
if [[ -x $sheet ]]; then
    days=(verylate-test-00 verylate-test-01 verylate-test-02)
    files=()
    for when in before after; do
        for day in "${days[@]}"; do files+=("$out/$day/$when/overlays/00005.png"); done
    done
    "$sheet" --cols 3 --scale 0.75 "$out/verylate-before-after.png" "${files[@]}"
else
    echo "no $sheet: no contact sheet (cargo build --release --example contact_sheet)"
fi
