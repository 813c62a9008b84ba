# Top-level training config: `python train.py stage=<detect|rough|refine_pretrain|refine> [loss=cosine|l1] [experiment=...]`.
# Groups are composed in this order; a stage file overrides the model (and may add callbacks).
defaults:
  - data: builtin
  - model: rough
  - stage: rough
  - loss: cosine
  - trainer: default
  - callbacks: default
  - logger: csv
  - paths: default
  - experiment: null
  # Stage-specific part of an experiment (conf/experiment_stage/<experiment>_<stage>.yaml), when it exists.
  - optional experiment_stage: ${experiment}_${stage}
  - debug: null
  - _self_

task_name: train
seed: 0
# If set, the trained stage is also written (atomically) as ${checkpoint_dir}/${stage_name}.ckpt, the layout
# `kspecpose predict --checkpoint-dir` reads.
checkpoint_dir: null
# Resume: a checkpoint path, or `last` for ${paths.output_dir}/checkpoints/last.ckpt when it exists.
ckpt_path: null
# Run the datamodule's test split after fitting.
test: false

hydra:
  run:
    dir: ${paths.output_dir}
  job:
    chdir: false
