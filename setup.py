"""The wheel carries the shipped models: `build_py` copies the checkout's `models/` (every card, its ONNX
graphs, DEFAULT, RESULTS.json) into the package as `service/shipped_models/`, where `service.paths`
finds them when no checkout is beside the code. An editable install keeps reading `models/` in place
(models written there are found at once), so nothing is copied then. Everything else is in
pyproject.toml."""

from __future__ import annotations

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
SHIPPED = "shipped_models"  # service/<SHIPPED>/ inside the wheel; service.paths.SHIPPED_MODELS names it too


class BuildPyWithModels(build_py):
    """`build_py` plus a copy of `models/` (no `runs`, caches or checkpoints) into `service/shipped_models`."""

    def run(self) -> None:
        super().run()
        src = HERE / "models"
        if getattr(self, "editable_mode", False) or not (src / "DEFAULT").is_file():
            return  # editable: models/ is read in place; a stub tree (the Docker layer) has none
        dst = Path(self.build_lib) / "service" / SHIPPED
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__", "*.pt", ".*"))


setup(cmdclass={"build_py": BuildPyWithModels})
