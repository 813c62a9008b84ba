# @package _global_
# PLACEHOLDER owned by the rough-stage helper.
defaults:
  - override /model: rough
stage_name: rough
monitor: val/loss
monitor_mode: min
