#!/usr/bin/env bash
# The main job end to end on the bundled real data, with the embedded
# defaults (local executor, local files):
#   G1 LeRobot episodes: ingest -> verify -> train a FACT tokenizer (a short
#   CPU run, to show training) -> tokenize with the shipped checkpoint
#   (models/fact-g1-L16) -> verify -> its test-episode MSE; VQA ingest + template embodied VQA +
#   multiple-choice reasoning questions (make-eriq) and their frames decoded (frames) ->
#   curriculum stages 2 and 3 (exact Qwen token counts), stage 2 packed into
#   token sequences; and the real WX200 ROS 1 bag -> chunks.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
source scripts/env.sh
cargo build --release --locked -q
bin="$CARGO_TARGET_DIR/release/pipeline"
"$bin" ingest --config configs/demo-g1.toml --out out/demo-g1 "$@"
"$bin" shards verify out/demo-g1
"$bin" train-tokenizer --config configs/fact-demo.toml --data out/demo-g1 --out out/fact-demo
"$bin" tokenize --model models/fact-g1-L16 --data out/demo-g1 --out out/codes-demo
"$bin" shards verify out/codes-demo
"$bin" eval-tokenizer --model models/fact-g1-L16 --data out/demo-g1 --split test --json out/eval-fact-g1-L16.json
"$bin" ingest-vqa --config configs/vqa-demo.toml --out out/vqa-demo
"$bin" make-embodied-vqa --chunks out/demo-g1 --out out/embodied-g1 --video-root data/lerobot-v21-unitree-g1
"$bin" make-eriq --chunks out/demo-g1 --out out/eriq-g1
# G1 publishes 2 of its 100 head-camera videos: the other references fail by
# name and the command exits 2 (partial), which the demo expects.
"$bin" frames --from out/eriq-g1/train --video-root data/lerobot-v21-unitree-g1 --out out/frames-g1 || [ $? -eq 2 ]
"$bin" mix --stage 2 --config configs/mix-paper.toml --out out/mix-stage2
"$bin" mix --stage 3 --config configs/mix-paper.toml --out out/mix-stage3
"$bin" pack --stage 2 --config configs/mix-paper.toml --out out/pack-stage2
"$bin" ingest --config configs/bag-wx200.toml --out out/bag-wx200
echo
echo "Chunks:        out/demo-g1   ($bin shards inspect out/demo-g1)"
echo "Statistics:    out/demo-g1/stats.json"
echo "Tokenizer:     out/fact-demo (train_report.json: validation MSE); shipped: models/fact-g1-L16"
echo "Action codes:  out/codes-demo ($bin shards inspect out/codes-demo); MSE on test episodes: out/eval-fact-g1-L16.json"
echo "Stage streams: out/mix-stage2, out/mix-stage3 (python/vla_stream reads them); packed: out/pack-stage2"
echo "Reasoning MC:  out/eriq-g1 (train/ vqa shards, eriq/ held-out ERIQ files); frames: out/frames-g1"
echo "WX200 bag:     out/bag-wx200 ($bin bag info tests/data/bags/ros1/waist_diagnostics.bag)"
echo "Job progress:  $bin jobs status out/demo-g1"
