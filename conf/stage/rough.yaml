# @package _global_
# Stage 2 of the cascade: rough pose from a crop (`python train.py stage=rough`).
defaults:
  - override /model: rough

stage_name: rough
# The decoded rotation's symmetric-aware median error: what the refiner downstream depends on.
monitor: val/rot_err_median_deg
monitor_mode: min
