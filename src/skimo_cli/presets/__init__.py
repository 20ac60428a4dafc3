"""Presets: the pydantic schema and the loader that stacks overlays and ``--set`` overrides."""

from skimo_cli.presets.loader import (
    available_presets,
    load_preset,
    preset_from_dict,
    preset_to_dict,
    validate_preset_file,
)
from skimo_cli.presets.schema import Preset

__all__ = [
    "Preset",
    "available_presets",
    "load_preset",
    "preset_from_dict",
    "preset_to_dict",
    "validate_preset_file",
]
