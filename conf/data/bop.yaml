# A BOP dataset on disk (ours from `kspecpose generate`, T-LESS, ITODD, ...): `data=bop data.root=/path/to/dataset`.
defaults:
  - builtin
  - _self_
source: bop
root: ???              # mandatory: the folder holding models/ and the split folders
objects: null          # null = every model in models_info.json; or obj_ids / built-in names
train_split: train
val_split: null        # null = hold out num_val samples (whole images) of train_split
test_split: null
num_train: null        # null = all
num_val: 200
num_test: null
