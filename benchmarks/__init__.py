"""The benchmark scripts, importable as a package from the repository root (`benchmarks.load_ws`, ...).

Each module is also a script (`.venv/bin/python benchmarks/NAME.py`): a script puts the repository root
on `sys.path` and imports its siblings as `benchmarks.NAME`, as the tests do (pytest runs from the root).
Shared with the tests: `load_ws` (the load generator, `imu_stream`, `start_server`/`stop_server`),
`replicas` (Redis + HAProxy + replicas on loopback) and `session_table` (a session table driven without a
socket). Not part of the installed package (pyproject's packages are service, training and export).
"""
