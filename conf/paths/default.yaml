# Fixed (not timestamped) per stage, so that `ckpt_path=last` finds the previous run of the same stage.
output_dir: runs/${stage_name}
