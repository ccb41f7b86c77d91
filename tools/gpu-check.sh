#!/usr/bin/env bash
# The one-call GPU check: the adapter (or exactly why there is none), then on it the model's
# forward latency at 2 / 8 / 64 focal agents, `bench latency`, training steps of 1, 4 and 28
# scenes with the device memory each needs, the same in f16-mixed (forward, 1 and 28 scenes),
# the attention kernels' other block sizes, and 50-step training runs in f32 and f16-mixed
# that write checkpoints. Every figure goes to $OUT as JSON (summary.json lists each stage with
# its status, time and file), each stage's log beside it. Each stage has its own time limit,
# and all of them end within 8 minutes.
#
# Usage, from the repository root: tools/gpu-check.sh [--quick] [--allow-software] [--scenario FILE]
#   --quick            the smallest sizes (the tiny model: 2 focal agents, 1-scene steps and a
#                      2-step run), for a software Vulkan
#   --allow-software   accept a software adapter (Mesa's lavapipe) when no GPU is found
#   --scenario FILE    a WOMD file whose first scenario the benches use (default: a generated one)
# Environment: SCENEMOTION_BIN (default target/dist/scenemotion, else scenemotion on PATH; a
#   binary compressed with gzip, xz or zstd, named .gz, .xz or .zst, is unpacked first),
#   OUT (default gpu-check-out). The training run's data and checkpoint go to a scratch folder
#   that is removed at the end: $OUT holds figures and logs only.
set -uo pipefail
cd "$(dirname "$0")/.."

quick=0 allow_software=0 scenario=()
while [ $# -gt 0 ]; do
  case $1 in
    --quick) quick=1 ;;
    --allow-software) allow_software=1 ;;
    --scenario) scenario=("$2"); shift ;;
    *) echo "unknown argument $1 (see the head of $0)" >&2; exit 2 ;;
  esac
  shift
done
out=${OUT:-gpu-check-out}
mkdir -p "$out"
out=$(cd "$out" && pwd)
scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
bin=${SCENEMOTION_BIN:-target/dist/scenemotion}
case $bin in
  *.gz | *.xz | *.zst)
    unpack=(gzip -dc); [ "${bin##*.}" = xz ] && unpack=(xz -dc); [ "${bin##*.}" = zst ] && unpack=(zstd -dcq)
    "${unpack[@]}" "$bin" > "$scratch/scenemotion" && chmod +x "$scratch/scenemotion" \
      || { echo "could not unpack $bin with ${unpack[0]}" >&2; exit 2; }
    echo "unpacked $bin ($(stat -c %s "$bin") bytes) with ${unpack[0]}"
    bin=$scratch/scenemotion
    ;;
esac
[ -x "$bin" ] || bin=$(command -v scenemotion || true)
[ -n "$bin" ] && [ -x "$bin" ] || { echo "no scenemotion binary: set SCENEMOTION_BIN or build with deploy/container/build.sh" >&2; exit 2; }
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-$(mktemp -d)}
started=$(date +%s)
deadline=$((started + 470))
stages=()
failed=0

# stage NAME LIMIT_SECONDS JSON_FILE COMMAND...: runs COMMAND with its output in $out/NAME.log,
# stopped at LIMIT or at the deadline, whichever is first.
stage() {
  local name=$1 limit=$2 json=$3
  shift 3
  local left=$((deadline - $(date +%s)))
  [ "$left" -lt "$limit" ] && limit=$left
  if [ "$limit" -le 5 ]; then
    echo "== $name: skipped, out of time"
    stages+=("{\"stage\": \"$name\", \"status\": \"skipped (out of time)\"}")
    failed=1
    return 1
  fi
  echo "== $name (at most ${limit} s)"
  local t0 status
  t0=$(date +%s%N)
  timeout --kill-after=10 "$limit" "$@" > "$out/$name.log" 2>&1
  status=$?
  local ms=$((($(date +%s%N) - t0) / 1000000))
  local seconds
  seconds=$((ms / 1000)).$(printf %03d $((ms % 1000)))
  grep -v '^\s*$' "$out/$name.log" | grep -vE 'INFO|DEBUG' | tail -n 12
  local verdict=ok
  [ "$status" -eq 124 ] || [ "$status" -eq 137 ] && verdict="timed out after $limit s"
  [ "$status" -ne 0 ] && [ "$verdict" = ok ] && verdict="failed (exit status $status)"
  [ "$verdict" = ok ] || failed=1
  echo "   $verdict in ${seconds} s"
  # The stage's own JSON, inlined, so summary.json holds every figure.
  local figures=null
  [ -n "$json" ] && [ -s "$out/$json" ] && figures=$(cat "$out/$json")
  stages+=("{\"stage\": \"$name\", \"status\": \"$verdict\", \"seconds\": $seconds, \"log\": \"$name.log\", \"file\": \"$json\", \"figures\": $figures}")
  [ "$verdict" = ok ]
}

# Why no adapter: each layer between the binary and a GPU, found or not.
diagnose() {
  local loader=no icds=() nvidia_icd=no driver=no
  { ldconfig -p 2>/dev/null | grep -q 'libvulkan\.so\.1'; } && loader=yes
  for d in /usr/lib/x86_64-linux-gnu /usr/lib64 /usr/lib /usr/local/lib; do [ -e "$d/libvulkan.so.1" ] && loader=yes; done
  local named="${VK_DRIVER_FILES:-}:${VK_ICD_FILENAMES:-}"
  for f in /etc/vulkan/icd.d/*.json /usr/share/vulkan/icd.d/*.json /usr/local/share/vulkan/icd.d/*.json ${named//:/ }; do
    [ -f "$f" ] && icds+=("$f") && grep -qi nvidia "$f" && nvidia_icd=yes
  done
  [ -r /proc/driver/nvidia/version ] && driver=yes
  echo "Vulkan loader (libvulkan.so.1): $loader"
  echo "Vulkan ICD files: ${icds[*]:-none}"
  echo "NVIDIA Vulkan ICD: $nvidia_icd"
  echo "NVIDIA kernel driver: $driver$([ $driver = yes ] && echo ", $(head -n 1 /proc/driver/nvidia/version)")"
  if command -v nvidia-smi >/dev/null; then
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1 | sed 's/^/nvidia-smi: /'
  else
    echo "nvidia-smi: not found"
  fi
  if [ $loader = no ]; then reason="no Vulkan loader (install libvulkan1)"
  elif [ $driver = yes ] && [ $nvidia_icd = no ]; then reason="an NVIDIA driver but no NVIDIA Vulkan ICD file (in a container: NVIDIA_DRIVER_CAPABILITIES must include graphics; otherwise install the driver's Vulkan part)"
  elif [ $driver = no ] && [ $nvidia_icd = yes ]; then reason="an NVIDIA Vulkan ICD file but no NVIDIA driver loaded (/proc/driver/nvidia/version missing)"
  elif [ ${#icds[@]} -eq 0 ]; then reason="no Vulkan ICD file at all (no GPU driver, no software Vulkan)"
  elif [ $driver = no ]; then reason="no NVIDIA driver loaded and no NVIDIA Vulkan ICD (the ICD files present are other vendors' or software ones)"
  else reason="the loader, the NVIDIA ICD file and the driver are there, but no adapter answered (see devices.log)"
  fi
  echo "verdict: $reason"
}

echo "scenemotion GPU check: $bin ($(stat -c %s "$bin") bytes), figures under $out"
diagnose | tee "$out/diagnosis.txt"
if command -v nvidia-smi >/dev/null; then
  nvidia-smi --query-gpu=name,driver_version,memory.total,memory.used --format=csv > "$out/nvidia-smi.csv" 2>&1
fi

require=(--require-gpu)
[ $allow_software = 1 ] && require=()
if ! stage devices 60 devices.json "$bin" devices --json "$out/devices.json" "${require[@]}"; then
  # A headless node whose driver's GLX library wants a display: try its EGL library instead.
  egl=/usr/local/share/scenemotion/vulkan/nvidia_icd_egl.json
  [ -f "$egl" ] || egl=deploy/container/nvidia_icd_egl.json
  if [ -r /proc/driver/nvidia/version ] && VK_DRIVER_FILES=$egl "$bin" devices "${require[@]}" > "$out/devices-egl.log" 2>&1; then
    echo "   found through the driver's EGL library: continuing with VK_DRIVER_FILES=$egl"
    export VK_DRIVER_FILES=$egl
    failed=0
    stages=()
    "$bin" devices --json "$out/devices.json" > "$out/devices.log" 2>&1
  else
    reason=$(grep '^verdict' "$out/diagnosis.txt" | cut -d' ' -f2-)
    if grep -q '"device_type": "Cpu"' "$out/devices.json" 2>/dev/null \
      && ! grep -qE '"device_type": "(DiscreteGpu|IntegratedGpu|VirtualGpu|Other)"' "$out/devices.json"; then
      reason="only a software adapter answered (--allow-software accepts it): $reason"
    fi
    echo "no usable adapter: $reason"
    printf '{"ok": false, "diagnosis": "%s", "stages": [%s]}\n' \
      "$(echo "$reason" | sed 's/"/\\"/g')" "$(IFS=,; echo "${stages[*]}")" > "$out/summary.json"
    exit 1
  fi
fi

if [ $quick = 1 ]; then
  focal=2 steps_sizes=(1) mixed_steps_sizes=(1) run_steps=2 run_batch=1 iterations=1 other_tiles=(48x24)
  tiny=(--config configs/model-tiny.toml)
  # The tiny model's keys as overrides of the run config's [model].
  mapfile -t tiny_overrides < <(grep -E '^[a-z_]+ *=' configs/model-tiny.toml | sed -E 's/ *= */=/; s/ *#.*//; s/^/model./')
else
  focal=2,8,64 steps_sizes=(1 4 28) mixed_steps_sizes=(1 28) run_steps=50 run_batch=28 iterations=3 other_tiles=(128x32 64x64)
  tiny=() tiny_overrides=()
fi

stage forward 60 bench-forward.json "$bin" bench model "${scenario[@]}" "${tiny[@]}" --backend wgpu --focal "$focal" --train-scenes \
  --iterations "$iterations" --json "$out/bench-forward.json"
stage latency 50 bench-latency.json "$bin" bench latency "${scenario[@]}" "${tiny[@]}" --backend wgpu --focal "$focal" \
  --iterations $((iterations * 3)) --json "$out/bench-latency.json"
for scenes in "${steps_sizes[@]}"; do
  limit=40; [ "$scenes" -ge 4 ] && limit=50; [ "$scenes" -ge 28 ] && limit=110
  stage "train-step-$scenes" $limit "bench-train-$scenes.json" "$bin" bench model "${scenario[@]}" "${tiny[@]}" --backend wgpu \
    --focal --train-scenes "$scenes" --iterations "$iterations" --json "$out/bench-train-$scenes.json"
done
# The same in f16-mixed (matrix products and attention in f16, the rest in f32): forward
# latency, and training steps at the smallest and largest batch.
stage forward-f16-mixed 60 bench-forward-f16-mixed.json "$bin" bench model "${scenario[@]}" "${tiny[@]}" --backend wgpu \
  --precision f16-mixed --focal "$focal" --train-scenes --iterations "$iterations" --json "$out/bench-forward-f16-mixed.json"
for scenes in "${mixed_steps_sizes[@]}"; do
  limit=40; [ "$scenes" -ge 28 ] && limit=110
  stage "train-step-$scenes-f16-mixed" $limit "bench-train-$scenes-f16-mixed.json" "$bin" bench model "${scenario[@]}" "${tiny[@]}" \
    --backend wgpu --precision f16-mixed --focal --train-scenes "$scenes" --iterations "$iterations" \
    --json "$out/bench-train-$scenes-f16-mixed.json"
done
# The attention kernels' other blocks (the stages above ran the default, 64x32): forward at the
# larger size and a 1-scene step, whose backward pass runs the dK/dV kernel.
for tiles in "${other_tiles[@]}"; do
  stage "tiles-$tiles" 25 "bench-tiles-$tiles.json" "$bin" bench model "${scenario[@]}" "${tiny[@]}" --backend wgpu \
    --focal "${focal##*,}" --train-scenes 1 --iterations 1 --attention-tiles "$tiles" --json "$out/bench-tiles-$tiles.json"
done
# The training run: generated scenes (nothing to download), in-process data, a checkpoint at the end.
stage synth 20 "" "$bin" synth --out "$scratch/data" --scenarios $((run_batch * 8)) --shards 2
stage train-run 120 train-run.json "$bin" train --config configs/train-paper.toml --resume none --json "$out/train-run.json" \
  "run.out=\"$scratch/run\"" "data.train=[\"$scratch/data/training.tfrecord-*-of-00002\"]" "data.val=[]" \
  "data.batch_scenes=$run_batch" "data.sampling=\"shuffle\"" "schedule.max_steps=$run_steps" \
  "checkpoint.every_steps=$run_steps" "metrics.addr=\"127.0.0.1:0\"" "backend.name=\"wgpu\"" "${tiny_overrides[@]}"
stage train-run-f16-mixed 120 train-run-f16-mixed.json "$bin" train --config configs/train-paper.toml --resume none \
  --json "$out/train-run-f16-mixed.json" "run.out=\"$scratch/run-f16-mixed\"" \
  "data.train=[\"$scratch/data/training.tfrecord-*-of-00002\"]" "data.val=[]" "data.batch_scenes=$run_batch" \
  "data.sampling=\"shuffle\"" "schedule.max_steps=$run_steps" "checkpoint.every_steps=$run_steps" \
  "metrics.addr=\"127.0.0.1:0\"" "backend.name=\"wgpu\"" "backend.precision=\"f16-mixed\"" "${tiny_overrides[@]}"
if checkpoint=$(ls -d "$scratch"/run/checkpoints/step-* 2> /dev/null | tail -n 1); then
  echo "checkpoint written: $(basename "$checkpoint"), $(du -sb "$checkpoint" | cut -f1) bytes"
else
  echo "no checkpoint was written"; failed=1
fi

total=$(( $(date +%s) - started ))
printf '{"quick": %s, "seconds": %s, "ok": %s, "stages": [%s]}\n' \
  "$([ $quick = 1 ] && echo true || echo false)" "$total" "$([ $failed = 0 ] && echo true || echo false)" \
  "$(IFS=,; echo "${stages[*]}")" > "$out/summary.json"
echo "GPU check $([ $failed = 0 ] && echo passed || echo FAILED) in $total s; figures in $out"
exit $failed
