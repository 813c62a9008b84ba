# `kspecpose generate [key=value ...]`: write a synthetic BOP dataset of specular parts.
# Example: kspecpose generate output_dir=data/synth num_scenes=100 images_per_scene=10 objects=[pulley,nut] num_workers=4
# Rerunning with the same settings resumes: complete scenes are kept, missing ones rendered.
output_dir: data/kspecpose_synth
split: train
num_scenes: 10
images_per_scene: 5
# Built-in part names (pulley, housing, nut, shaft, pulley_with_screw), their obj_ids 1..5, or mesh files (.ply/.obj/.stl, mm).
objects: [pulley, housing, nut, shaft, pulley_with_screw]
units: auto         # of the mesh files: auto (mm, or m when the part is under 1 unit across) | mm | cm | in | m
seed: 0
width: 640
height: 480
image_format: jpg   # jpg | png
num_workers: 0      # 0 = render in this process; N = N spawned worker processes
backend: gl         # mask/depth renderer: gl | torch
progress: true
# Any other SceneParams field (kspecpose/data/scenes.py), e.g. scene.distance_range=[150,400] scene.augment=false
scene:
  fx: 615.0
  fy: 615.0
  distance_range: [200.0, 600.0]
  elevation_range_deg: [20.0, 85.0]
  num_objects: [2, 5]
  num_distractors: [1, 4]
  depth_scale: 0.1
  augment: true
