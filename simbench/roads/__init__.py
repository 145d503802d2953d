"""Road sources -> ground-truth `RoadMap`s, lane graphs and ego-frame `MapPatch`es."""

from simbench.roads.patch import BevRange, MapPatch, PatchExtractor, equivalent_orderings
from simbench.roads.source import ROAD_SOURCES, RoadBuild, RoadSource, make_road_source
from simbench.roads.types import CLASS_NAMES, Lane, LaneGraph, MapClass, MapElement, RoadMap

__all__ = [
    "CLASS_NAMES",
    "ROAD_SOURCES",
    "BevRange",
    "Lane",
    "LaneGraph",
    "MapClass",
    "MapElement",
    "MapPatch",
    "PatchExtractor",
    "RoadBuild",
    "RoadMap",
    "RoadSource",
    "equivalent_orderings",
    "make_road_source",
]
