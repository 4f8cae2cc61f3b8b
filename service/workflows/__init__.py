"""The typed function API: one module per thing a user does, which the CLI (`service/commands/`), the
web API (`service/api/routes/`) and Python callers all call.

- `estimation`: a whole recording without ground truth → an orientation at every sample (`estimate`,
  and `choose_method`: the default model or, on another IMU, a generic filter).
- `live`: `Estimator`, the same methods sample by sample in-process (exported as `service.Estimator`).
- `evaluation`: the benchmark: methods × sequences with ground truth under a calibration protocol → rows.
- `model_runs`: one installed model over aligned sequences, with its card's calibration (what
  `evaluation` runs for `orinet:NAME`).
- `calibration`: the gyro bias of a segment with known orientation (the paper's GA through a model, or
  closed form at rest) and each method's rest calibration (`method_calibration`).
- `leaderboard`: the methods' figures as tables; `tuning`: the classical gains' grid search.

The calibration types: `service.core.segment` (`Calibration`, what a protocol gives a method;
`CalibrationSegment`, samples with the orientation known at each); `calibration.CalibrationResult`.
"""
