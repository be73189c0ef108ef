"""The `sensors` option of the EM trackers: which keypoint each sensor sits on.

Shared by `ndi-aurora`, `polhemus-liberty` and `em-csv`. A sample is stored under the name its
sensor maps to, and the comparison with the camera looks for the keypoint names (DESIGN §5,
§8), so a misspelt or non-string name would record a whole session whose EM reference lines
up with nothing: it is refused before the device opens.
"""

from __future__ import annotations

from typing import Any, Callable

from edge_agent.types import CLINICAL_POINTS, KEYPOINT_NAMES, PluginError


def sensor_map(sensors: dict[Any, Any], owner: str, key: Callable[[str], str] = str,
               key_kind: str = "") -> dict[str, str]:
    """Sensor id → keypoint name; a PluginError names a bad entry.

    `key` normalises a sensor id to the form the device's records carry ("01" → "1" for a
    Liberty station) and raises ValueError for one the device cannot have (`key_kind` says what
    it should be); two ids that normalise alike are refused, not merged."""
    out: dict[str, str] = {}
    for sensor, name in sensors.items():
        if not isinstance(name, str) or name not in KEYPOINT_NAMES:
            raise PluginError(f"{owner}: sensors {str(sensor)!r} = {name!r} is not a keypoint "
                              f"name ({', '.join(CLINICAL_POINTS)}, or another of the 21 hand "
                              "landmarks or the marker names)")
        try:
            normal = key(str(sensor))
        except ValueError:
            raise PluginError(f"{owner}: sensors key {str(sensor)!r} is not {key_kind}") from None
        if normal in out:
            raise PluginError(f"{owner}: sensors {str(sensor)!r} names sensor {normal} again")
        out[normal] = name
    return out
