"""Turn a ``navsim_bridge.maps.MapAPI`` (nuPlan GPKG reader) into the cache builders' :class:`RoadMap`.

The whole city is converted once per process and cached (``load_road_map``): the cache builders then run on
plain dicts and their own STRtrees. Layer order is the GPKG feature order, which is nuPlan's data-frame order,
so proximal queries list objects in the same order as nuPlan's ``get_proximal_map_objects``.
"""
from __future__ import annotations

import functools
from pathlib import Path

from ..maps import load_map, map_path

from .roadmap import (
    CARPARK_AREA, INTERSECTION, LANE, LANE_CONNECTOR, ROADBLOCK, ROADBLOCK_CONNECTOR, MapArea, MapBlock, MapLane,
    RoadMap,
)


def road_map_from_api(api) -> RoadMap:
    """Convert every lane, connector, block and area of one city map."""
    lanes: list[MapLane] = []
    for layer, kind in (("LANE", LANE), ("LANE_CONNECTOR", LANE_CONNECTOR)):
        for obj in api.objects(layer).values():
            lanes.append(
                MapLane(
                    id=str(obj.id),
                    kind=kind,
                    block_id=str(obj.roadblock_id),
                    polygon=obj.polygon,
                    baseline=obj.baseline_path.poses,
                    speed_limit_mps=obj.speed_limit_mps,
                    incoming=[str(i) for i in obj.incoming_ids],
                    outgoing=[str(i) for i in obj.outgoing_ids],
                )
            )
    blocks: list[MapBlock] = []
    for layer, kind in (("ROADBLOCK", ROADBLOCK), ("ROADBLOCK_CONNECTOR", ROADBLOCK_CONNECTOR)):
        for obj in api.objects(layer).values():
            blocks.append(
                MapBlock(
                    id=str(obj.id),
                    kind=kind,
                    polygon=obj.polygon,
                    lane_ids=[str(i) for i in obj.interior_ids],
                    incoming=[str(i) for i in obj.incoming_ids],
                    outgoing=[str(i) for i in obj.outgoing_ids],
                )
            )
    areas: list[MapArea] = []
    for layer, kind in (("INTERSECTION", INTERSECTION), ("CARPARK_AREA", CARPARK_AREA)):
        for obj in api.objects(layer).values():
            areas.append(MapArea(id=str(obj.id), kind=kind, polygon=obj.polygon))
    return RoadMap(lanes, blocks, areas, name=getattr(api, "map_name", "map"))


@functools.lru_cache(maxsize=8)
def _load(maps_root: str, map_name: str, mtime_ns: int) -> RoadMap:

    return road_map_from_api(load_map(maps_root, map_name))


def load_road_map(maps_root: str | Path, map_name: str) -> RoadMap:
    """The RoadMap of ``map_name`` below ``maps_root`` (cached per file and modification time).

    Errors (missing json / gpkg / layer / column) are the maps package's ``MapError`` (a ValueError).
    """

    path = map_path(maps_root, map_name)
    return _load(str(Path(maps_root).resolve()), map_name, path.stat().st_mtime_ns)
