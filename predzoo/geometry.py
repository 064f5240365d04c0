"""Small geometry helpers shared by the data, evaluation and SUMO-town code."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap radians to (−π, π]."""
    return np.pi - np.mod(np.pi - a, 2 * np.pi)


def polygon_union(polygons: Sequence[shapely.Geometry]) -> shapely.Geometry:
    """The prepared union of ``polygons``, repaired and kept polygonal.

    Repairing or unioning touching polygons can yield a ``GeometryCollection`` with stray lines and
    points; a prepared collection answers ``contains_xy`` thousands of times slower than a
    (multi)polygon, and its lines hold no area anyway, so only the polygonal parts are kept.
    """
    fixed = [p if p.is_valid else shapely.make_valid(p) for p in polygons]
    geom = shapely.union_all(fixed) if fixed else shapely.Polygon()
    if geom.geom_type not in ("Polygon", "MultiPolygon"):
        parts = [g for g in shapely.get_parts(geom) if g.geom_type in ("Polygon", "MultiPolygon")]
        geom = shapely.union_all(parts) if parts else shapely.Polygon()
    shapely.prepare(geom)
    return geom
