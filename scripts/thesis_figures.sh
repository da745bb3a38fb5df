#!/usr/bin/env bash
# Every figure of the thesis, offline, into OUT (default out/thesis): Figs. 4.2-4.6, 5.1, 5.2,
# 6.2-6.7. Deterministic; about a minute on one core. Run from the repository's root:
#   scripts/thesis_figures.sh [OUT]
set -euo pipefail
OUT=${1:-out/thesis}
MS=${MS:-mission-service}
# ch. 4: VTP and NLGL in closed loop with the MPC (Figs. 4.2-4.6)
$MS report --guidance --out "$OUT/ch4"
# ch. 5: the visibility graph of the urban arena (Fig. 5.1) and the MPC flying it (Fig. 5.2)
$MS plan --planner visibility --obstacles configs/urban_world.json --start 2,2 --goal 38,38 \
  --alpha 2 --clearance-m 0 --png "$OUT/ch5/fig5_1_visibility.png"
$MS simulate --config configs/urban.toml --log "$OUT/ch5/flight.csv" \
  --summary "$OUT/ch5/summary.json"
$MS report "$OUT/ch5/flight.csv" --out "$OUT/ch5"
# ch. 6: alpha on the 50 x 50 m terrain (Fig. 6.2), the mission (Figs. 6.3-6.5) and the 10 m
# threat reported 9.9 s into the track at 60 % of the path (Figs. 6.6, 6.7)
$MS plan --terrain mission_service/data/terrain_50.npz --start 5,5 --goal 45,45 \
  --alpha 0,0.2,2 --png "$OUT/ch6/fig6_2_alpha.png"
$MS simulate --config configs/default.toml --log "$OUT/ch6/flight.csv" \
  --summary "$OUT/ch6/summary.json"
$MS report "$OUT/ch6/flight.csv" --out "$OUT/ch6"
$MS simulate --config configs/default.toml --threat 25.5,32.5,10@9.9 \
  --log "$OUT/ch6_threat/flight.csv" --summary "$OUT/ch6_threat/summary.json"
$MS report "$OUT/ch6_threat/flight.csv" --out "$OUT/ch6_threat"
