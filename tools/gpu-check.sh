#!/usr/bin/env bash
# The one-call GPU check: the adapter (or exactly why there is none) with the compiler route its
# kernels take and the cooperative-matrix (tensor-core) shapes it offers; then on it the matrix
# {route} x {f32, f16-mixed}: forward latency at 2 / 8 / 64 focal agents and training steps of 1
# and 28 scenes with the device memory each needs; then, in the best of those modes, `bench
# latency`, the attention kernels' other block sizes and a 50-step training run that writes a
# checkpoint; and one table of it all (table.txt). Every figure goes to $OUT as JSON
# (summary.json lists each stage with its status, time and file), each stage's log beside it.
# Each stage has its own time limit, and all of them end within 9 minutes.
#
# Usage, from the repository root: tools/gpu-check.sh [--quick] [--allow-software] [--scenario FILE]
#   --quick            the smallest sizes (the tiny model: 2 focal agents, 1-scene steps and a
#                      2-step run), for a software Vulkan
#   --allow-software   accept a software adapter (Mesa's lavapipe) when no GPU is found
#   --scenario FILE    a WOMD file whose first scenario the benches use (default: a generated one)
# Environment: SCENEMOTION_BIN, the GPU build (`--features vulkan`: SPIR-V on Vulkan adapters;
#   default target/dist/scenemotion, else scenemotion on PATH); SCENEMOTION_WGSL_BIN, optional,
#   a build with `--features wgpu` only, whose WGSL route is measured beside it; either may be
#   compressed with gzip, xz or zstd (named .gz, .xz or .zst) and is unpacked first. OUT (default
#   gpu-check-out). The training run's data and checkpoint go to a scratch folder that is
#   removed at the end: $OUT holds figures and logs only.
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
# unpacked BINARY NAME: BINARY, or where it was unpacked to when compressed.
unpacked() {
  local packed=$1 unpack=(gzip -dc)
  case $packed in
    *.gz | *.xz | *.zst)
      [ "${packed##*.}" = xz ] && unpack=(xz -dc); [ "${packed##*.}" = zst ] && unpack=(zstd -dcq)
      "${unpack[@]}" "$packed" > "$scratch/$2" && chmod +x "$scratch/$2" \
        || { echo "could not unpack $packed with ${unpack[0]}" >&2; return 1; }
      echo "unpacked $packed ($(stat -c %s "$packed") bytes) with ${unpack[0]}" >&2
      echo "$scratch/$2"
      ;;
    *) echo "$packed" ;;
  esac
}
bin=$(unpacked "${SCENEMOTION_BIN:-target/dist/scenemotion}" scenemotion) || exit 2
[ -x "$bin" ] || bin=$(command -v scenemotion || true)
[ -n "$bin" ] && [ -x "$bin" ] || { echo "no scenemotion binary: set SCENEMOTION_BIN or build with deploy/container/build.sh" >&2; exit 2; }
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-$(mktemp -d)}
started=$(date +%s)
deadline=$((started + 530))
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
  focal=2 train_scenes=1 run_steps=2 run_batch=1 iterations=1 other_tiles=(48x24)
  tiny=(--config configs/model-tiny.toml)
  # The tiny model's keys as overrides of the run config's [model]; and, for its 2-step run in
  # f16-mixed, a first loss scale its gradients survive (from about 2^10 up they overflow f16,
  # and both steps would be skipped).
  mapfile -t tiny_overrides < <(grep -E '^[a-z_]+ *=' configs/model-tiny.toml | sed -E 's/ *= */=/; s/ *#.*//; s/^/model./')
  tiny_overrides+=("backend.loss_scale_start=256.0")
else
  focal=2,8,64 train_scenes=1,28 run_steps=50 run_batch=28 iterations=3 other_tiles=(128x32 64x64)
  tiny=() tiny_overrides=()
fi

# The routes: the GPU build's (SPIR-V where the adapter has what it needs), and a WGSL-only
# build's on the same adapter when SCENEMOTION_WGSL_BIN names one. Each route's compiler is what
# its runtime reports for device 0 (the first "compiler" in devices.json is device index 0's).
# A route the binary refuses on this device (SPIR-V without the explicit workgroup layout, see
# docs/gpu.md) is reported and left out; the check fails only when no route is left.
route_of() { grep -o '"compiler": "[a-z]*"' "$1" 2> /dev/null | head -n 1 | cut -d'"' -f4; }
refusal_of() { grep -o '"refused": "[^"]*"' "$1" 2> /dev/null | head -n 1 | cut -d'"' -f4; }
routes=() route_bins=() route_devices=()
add_route() { # add_route BINARY DEVICES_JSON
  local route refusal
  route=$(route_of "$2") refusal=$(refusal_of "$2")
  route=${route:-unknown}
  if [ -n "$refusal" ]; then
    echo "route $route of $1: refused on this device: $refusal"
    stages+=("{\"stage\": \"route-$route\", \"status\": \"refused\", \"reason\": \"$(echo "$refusal" | sed 's/"/\\"/g')\"}")
  elif [ ${#routes[@]} -gt 0 ] && [ "$route" = "${routes[0]}" ]; then
    echo "route $route of $1: the same as the GPU build's, measured once"
  else
    routes+=("$route") route_bins+=("$1") route_devices+=("$2")
  fi
}
add_route "$bin" "$out/devices.json"
if [ -n "${SCENEMOTION_WGSL_BIN:-}" ]; then
  wgsl_bin=$(unpacked "$SCENEMOTION_WGSL_BIN" wgsl) || exit 2
  stage devices-wgsl 60 devices-wgsl.json "$wgsl_bin" devices --json "$out/devices-wgsl.json" "${require[@]}" \
    && add_route "$wgsl_bin" "$out/devices-wgsl.json"
fi
if [ ${#routes[@]} -eq 0 ]; then
  echo "no route runs on this device (set SCENEMOTION_WGSL_BIN to a build with --features wgpu alone)"
  printf '{"ok": false, "diagnosis": "every route refused", "stages": [%s]}\n' "$(IFS=,; echo "${stages[*]}")" > "$out/summary.json"
  exit 1
fi
echo "routes: ${routes[*]}"

# The matrix, route x precision: forward latency at each focal-agent count and the trainer's
# steps (forward, backward, clipping, AdamW) with their device memory and host-device crossings
# (readbacks_per_step, uploads_per_step and their bytes in the JSON), in one process each, so
# that each pays for compiling its kernels once; each mode's timed steps (the largest batch
# among them) as a Chrome trace.
for i in "${!routes[@]}"; do
  for precision in f32 f16-mixed; do
    name=${routes[$i]}-$precision
    stage "$name" 150 "bench-$name.json" "${route_bins[$i]}" bench model "${scenario[@]}" "${tiny[@]}" --backend wgpu \
      --precision "$precision" --focal "$focal" --train-scenes "$train_scenes" --iterations "$iterations" \
      --json "$out/bench-$name.json" --trace "$out/trace-$name.json"
  done
done

# The best mode: the most scenes per second at the largest training batch.
best=$(for i in "${!routes[@]}"; do for precision in f32 f16-mixed; do
  f=$out/bench-${routes[$i]}-$precision.json
  [ -s "$f" ] && echo "$(grep -o '"scenes_per_second": [0-9.e+-]*' "$f" | tail -n 1 | awk '{print $2}') $i $precision"
done; done | sort -g -r | head -n 1)
best_index=$(echo "$best" | awk '{print $2}') best_precision=$(echo "$best" | awk '{print $3}')
best_index=${best_index:-0} best_precision=${best_precision:-f32}
best_bin=${route_bins[$best_index]}
echo "best mode: ${routes[$best_index]}, $best_precision"

stage latency 50 bench-latency.json "$best_bin" bench latency "${scenario[@]}" "${tiny[@]}" --backend wgpu \
  --precision "$best_precision" --focal "$focal" --iterations $((iterations * 3)) --json "$out/bench-latency.json"
# The attention kernels' other blocks (the matrix ran the default, 64x32), in the best mode:
# forward at the largest size and a 1-scene step, whose backward pass runs the dK/dV kernel.
for tiles in "${other_tiles[@]}"; do
  stage "tiles-$tiles" 40 "bench-tiles-$tiles.json" "$best_bin" bench model "${scenario[@]}" "${tiny[@]}" --backend wgpu \
    --precision "$best_precision" --focal "${focal##*,}" --train-scenes 1 --iterations 1 --attention-tiles "$tiles" \
    --json "$out/bench-tiles-$tiles.json"
done
# The training run in the best mode: generated scenes (nothing to download), in-process data, a
# checkpoint at the end.
stage synth 20 "" "$bin" synth --out "$scratch/data" --scenarios $((run_batch * 8)) --shards 2
stage train-run 120 train-run.json "$best_bin" train --config configs/train-paper.toml --resume none --json "$out/train-run.json" \
  "run.out=\"$scratch/run\"" "data.train=[\"$scratch/data/training.tfrecord-*-of-00002\"]" "data.val=[]" \
  "data.batch_scenes=$run_batch" "data.sampling=\"shuffle\"" "schedule.max_steps=$run_steps" \
  "checkpoint.every_steps=$run_steps" "metrics.addr=\"127.0.0.1:0\"" "backend.name=\"wgpu\"" \
  "backend.precision=\"$best_precision\"" "metrics.trace_steps=[2, 3]" "${tiny_overrides[@]}"
cp "$scratch/run/trace/rank-0.json" "$out/trace-train-run.json" 2> /dev/null || echo "the training run wrote no trace"
if checkpoint=$(ls -d "$scratch"/run/checkpoints/step-* 2> /dev/null | tail -n 1); then
  echo "checkpoint written: $(basename "$checkpoint"), $(du -sb "$checkpoint" | cut -f1) bytes"
else
  echo "no checkpoint was written"; failed=1
fi

# One table: the adapter, each route measured with its cooperative-matrix shapes, and the matrix's figures.
table() {
  local adapter
  adapter=$(grep -o '"name": "[^"]*"' "$out/devices.json" | head -n 1 | cut -d'"' -f4)
  echo "adapter: ${adapter:-unknown} ($(grep -o '"device_type": "[^"]*"' "$out/devices.json" | head -n 1 | cut -d'"' -f4))"
  for i in "${!routes[@]}"; do
    local devices=${route_devices[$i]}
    local shapes
    shapes=$(awk '/"cooperative_matrix_shapes"/ { on = 1; if ($0 ~ /\[\]/) on = 0; next } on && /\]/ { on = 0 }
      on { gsub(/^ *"|",?$/, ""); printf "%s%s", sep, $0; sep = "; " }' "$devices" | head -c 600)
    echo "route ${routes[$i]}: runtime $(grep -o '"runtime": "[^"]*"' "$devices" | head -n 1 | cut -d'"' -f4), storage buffers a kernel: $(grep -o '"storage_buffers_per_kernel": [0-9]*' "$devices" | head -n 1 | grep -o '[0-9]*$'), cooperative-matrix shapes: ${shapes:-none}"
  done
  printf '%-16s %-30s %-12s %-12s %-10s %-14s %-14s\n' "mode" "forward ms ($focal agents)" "step 1 ms" "step max ms" "scenes/s" "reserved GB" "reads/uploads"
  for i in "${!routes[@]}"; do
    for precision in f32 f16-mixed; do
      local f=$out/bench-${routes[$i]}-$precision.json
      [ -s "$f" ] || { printf '%-16s %s\n' "${routes[$i]}-$precision" "no figures (see ${routes[$i]}-$precision.log)"; continue; }
      awk -v mode="${routes[$i]}-$precision" '
        /"forward"/ { section = "forward" } /"training_step"/ { section = "step" }
        section == "forward" && /"median_ms"/ { gsub(/[^0-9.e+-]/, "", $2); fwd = fwd sep sprintf("%.1f", $2); sep = " / " }
        section == "step" && /"median_ms"/ { gsub(/[^0-9.e+-]/, "", $2); steps[++n] = sprintf("%.1f", $2) }
        section == "step" && /"scenes_per_second"/ { gsub(/[^0-9.e+-]/, "", $2); rate = sprintf("%.1f", $2) }
        section == "step" && /"device_reserved_peak_bytes"/ { gsub(/[^0-9.e+-]/, "", $2); gb = ($2 == "" ? "-" : sprintf("%.2f", $2 / 1e9)) }
        section == "step" && /"readbacks_per_step"/ { gsub(/[^0-9]/, "", $2); reads = $2 }
        section == "step" && /"uploads_per_step"/ { gsub(/[^0-9]/, "", $2); uploads = $2 }
        END { printf "%-16s %-30s %-12s %-12s %-10s %-14s %-14s\n", mode, fwd, steps[1], steps[n], rate, gb, reads "/" uploads }' "$f"
    done
  done
}
table | tee "$out/table.txt"

total=$(( $(date +%s) - started ))
printf '{"quick": %s, "seconds": %s, "ok": %s, "stages": [%s]}\n' \
  "$([ $quick = 1 ] && echo true || echo false)" "$total" "$([ $failed = 0 ] && echo true || echo false)" \
  "$(IFS=,; echo "${stages[*]}")" > "$out/summary.json"
echo "GPU check $([ $failed = 0 ] && echo passed || echo FAILED) in $total s; figures in $out"
exit $failed
