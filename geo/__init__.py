"""geo: geodesy for swarm-companion.

The coverage grid (row, col) <-> WGS84, mission areas (GeoJSON, KML, QGC geofence),
the downward camera model (pixel <-> ground) and mission files (TOML). Imports only
numpy and pyproj; no asyncio, MAVLink or MQTT.

    from geo import CoverageGrid, MissionArea, Camera, Pose, load_mission
"""

from geo.area import MissionArea
from geo.camera import Camera, Pose
from geo.errors import GeoError, MissionFileError
from geo.grid import CoverageGrid
from geo.projection import MAX_ABS_LAT_DEG, MAX_RADIUS_M, LocalProjection

__all__ = [
    "MAX_ABS_LAT_DEG",
    "MAX_RADIUS_M",
    "Camera",
    "CoverageGrid",
    "GeoError",
    "LocalProjection",
    "MissionArea",
    "MissionFileError",
    "Pose",
]
