# `kspecpose demo [key=value ...]` (the README's main job): generate the built-in data, train the cascade with
# experiment=cpu_quick, evaluate it and draw an overlay. Every step resumes: rerun to finish an interrupted run.
data_root: data/builtin
train_scenes: 40
test_scenes: 8
images_per_scene: 4
num_workers: 2            # generator processes
checkpoint_dir: checkpoints
experiment: cpu_quick
stages: [detect, identify, rough, refine]   # identify: the box classifier that labels the detector's boxes
# Extra Hydra overrides per stage, e.g. demo.train_overrides.rough=[trainer.max_epochs=2]
train_overrides:
  detect: []
  identify: []
  rough: []
  refine: []
evaluate_images: 16
# Extra overrides of every `kspecpose generate` (e.g. [width=320,height=240]) and `kspecpose evaluate` call.
generate_overrides: []
evaluate_overrides: []
template_table: true      # also print `evaluate mode=template boxes=gt` (the training-free cascade) beside the cascade
diagnose: true            # then where the cascade's poses are lost: the rough net alone from GT boxes (`mode=rough`),
                          # each refiner iteration, what the detector found (kspecpose.evaluation.diagnosis)
output_dir: outputs/demo
seed: 0
