import importlib
import os
from pathlib import Path
from types import ModuleType

import pytest

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("MPLBACKEND", "Agg")

ROOT = Path(__file__).resolve().parents[1]


def load_recipe(name: str) -> ModuleType:
    """Import ``recipes/<name>.py`` as ``recipes.<name>``: worker processes started with the
    spawn method can then unpickle the recipe's functions."""
    return importlib.import_module(f"recipes.{name}")


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT
