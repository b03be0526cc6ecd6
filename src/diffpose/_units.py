"""Length units of files whose world coordinates are not millimetres (XMALab's often cm)."""

from __future__ import annotations

_UNITS_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def unit_scale_mm(units: str, argument: str = "units") -> float:
    """Millimetres per unit of a length unit name: "mm" → 1, "cm" → 10, "m" → 1000.

    Raises:
        ValueError: any other value (the message names `argument` and the accepted units).
    """
    if not isinstance(units, str) or units.strip().lower() not in _UNITS_MM:
        raise ValueError(f"{argument} must be one of 'mm', 'cm', 'm' (the length unit of the "
                         f"file's world coordinates); got {units!r}.")
    return _UNITS_MM[units.strip().lower()]
