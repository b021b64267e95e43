#!/usr/bin/env bash
# On the GPU machine, from the repo root, after `scripts/device_bundle.sh` here:
#   bash bench/gpu_sac_loop.sh
# env-steps/s of the Bi-GRASP configs' SAC loop (collect + gradient updates, no reward
# model) as committed (256 envs x 8 steps, 512 updates of 1,024 per iteration: the
# updates set the pace) and at GPU scale: 4,096 or 8,192 envs x 1 step with fewer,
# larger updates. One JSON line per row in $OUT/bench_tasks.jsonl (bench/gpu_tasks.sh,
# BENCH_LOOP=1; BENCH_DEADLINE applies).
set -uo pipefail
pb="two_robot_push_box_y --config pipelines/push_box_bigrasp.toml"
dr="two_robot_lift_ycb_drawer --config pipelines/lift_ycb_drawer_bigrasp.toml"
# utd_ratio = updates / transitions per iteration: 1/64 of 4,096 is 64 updates.
scale="--set sac.steps_per_iteration=1"
BENCH_LOOP=1 BENCH_ITERS=${BENCH_ITERS:-20} BENCH_CASES="256 $pb
4096 $pb $scale --set sac.batch_size=4096 --set sac.utd_ratio=0.015625
4096 $pb $scale --set sac.batch_size=8192 --set sac.utd_ratio=0.0078125
4096 $pb $scale --set sac.batch_size=16384 --set sac.utd_ratio=0.00390625
8192 $pb $scale --set sac.batch_size=16384 --set sac.utd_ratio=0.00390625
256 $dr
4096 $dr $scale --set sac.batch_size=8192 --set sac.utd_ratio=0.0078125" \
  exec bash bench/gpu_tasks.sh
