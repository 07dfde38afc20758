"""Loading the MuJoCo scene that sim_robot simulates and cameras render (not a process).

A model is a built-in name (an MJCF file in processes/models/) or a path to any MJCF file.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import mujoco

BUILTIN_DIR = resources.files("teledemo.processes") / "models"


def builtin_models() -> list[str]:
    return sorted(
        p.name.removesuffix(".xml") for p in BUILTIN_DIR.iterdir() if p.name.endswith(".xml")
    )


def model_path(model: str) -> Path:
    """Resolve a built-in model name or an MJCF path; errors say which names exist."""
    builtin = BUILTIN_DIR / f"{model}.xml"
    if builtin.is_file():
        return Path(str(builtin))
    path = Path(model).expanduser()
    if path.is_file():
        return path
    raise FileNotFoundError(
        f"model {model!r} is neither a built-in ({', '.join(builtin_models())}) nor an MJCF file"
    )


def load_model(model: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(model_path(model)))
