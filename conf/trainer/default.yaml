_target_: pytorch_lightning.Trainer
# auto: a GPU when one is present, else the CPU.
accelerator: auto
devices: 1
max_epochs: 20
precision: 32-true
log_every_n_steps: 10
check_val_every_n_epoch: 1
deterministic: false
default_root_dir: ${paths.output_dir}
