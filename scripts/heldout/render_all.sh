#!/usr/bin/env bash
# Render the held-out evaluation set (docs/heldout.md) with Blender Cycles on
# the CPU, then check every scene with check_scene.py.
#
#   scripts/heldout/render_all.sh [OUT_DIR]        (default: data/heldout)
#
# Environment: THREADS = Cycles render threads (default: all cores),
# SAMPLES = samples per pixel (default 16, what the set was made with).
# A scene whose folder already holds manifest.json is skipped, so an
# interrupted run continues where it stopped.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
out=${1:-data/heldout}
threads=${THREADS:-$(nproc)}
samples=${SAMPLES:-16}

# kind, seed, views
scenes=(
  "table 1 14"
  "facade 2 12"
  "object 3 16"
  "shelf 4 14"
)

if ! command -v blender >/dev/null 2>&1; then
  echo "error: \`blender\` is not on PATH. Install it (Debian/Ubuntu: apt-get install -y blender;" >&2
  echo "the set was made with Debian 12's Blender 3.4.1) or put its folder on PATH." >&2
  exit 1
fi
if ! command -v python3 >/dev/null 2>&1; then
  echo "error: \`python3\` is not on PATH; check_scene.py needs it." >&2
  exit 1
fi
version=$(blender --version 2>/dev/null | head -n 1)
if [[ $version != "Blender 3.4."* ]]; then
  echo "warning: the set was made with Blender 3.4.1; $version builds the same scenes," >&2
  echo "but its pixels (and numbers measured on them) may differ." >&2
fi

mkdir -p "$out"
echo "$version, Cycles on the CPU, $samples samples/pixel, $threads threads -> $out"
start=$SECONDS
dirs=()
n=${#scenes[@]}
i=0
for spec in "${scenes[@]}"; do
  read -r kind seed views <<<"$spec"
  i=$((i + 1))
  dir=$out/$kind
  dirs+=("$dir")
  if [[ -f $dir/manifest.json ]]; then
    echo "[$i/$n] $kind: already rendered ($dir/manifest.json); skipped"
    continue
  fi
  if [[ -e $dir ]]; then
    echo "error: $dir exists without manifest.json (an interrupted render?); remove it and run again" >&2
    exit 1
  fi
  echo "[$i/$n] $kind: $views views, seed $seed (log: $dir.log)"
  scene_start=$SECONDS
  if ! blender -b --factory-startup -noaudio --python-exit-code 1 \
      --python "$here/render_scene.py" -- \
      --scene "$kind" --seed "$seed" --views "$views" \
      --samples "$samples" --threads "$threads" --out "$dir" 2>&1 \
      | tee "$dir.log" | grep --line-buffered '^\['; then
    echo "error: rendering $kind failed; the end of $dir.log:" >&2
    tail -n 25 "$dir.log" >&2
    echo "error: remove $dir before running again" >&2
    exit 1
  fi
  echo "[$i/$n] $kind: done in $((SECONDS - scene_start)) s"
done
echo "rendered in $((SECONDS - start)) s; checking"
python3 "$here/check_scene.py" "${dirs[@]}"
