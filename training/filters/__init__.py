"""The learned filters and the own-IMU recipe (numpy and scipy, no torch at import): the learned filter
around sins-tilt (`learned`), the learned VQF (`learned_vqf`), the `tilt` variant's fit (`tilt`, which
writes its checkpoint through `training.networks` only when asked) and the recipe that chooses among
them and the tuned classical filters (`recipe`, what `orinet train` runs without `--variant`).
"""
