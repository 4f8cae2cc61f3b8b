"""Training: `networks/` (the OriNet LSTM family, torch), `filters/` (the learned filters and the
own-IMU recipe, numpy), and what both use: the recordings (`data`), the presets (`config`), reports,
the `orinet train` command (`cli`) and carrying a long run between machines (`carry`).
"""
