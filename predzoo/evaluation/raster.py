"""The devkit's off-road test, vectorised: its drivable-area mask (only the window that holds the drivable
area, bit-packed) and its spline through each mode.

``nuscenes.eval.prediction.metrics.OffRoadRate`` rasterises the ``drivable_area`` layer of every map over
the real map's fixed canvas at 10 px/m (``NuScenesMapExplorer.get_map_mask(None, 0, ['drivable_area'])``:
about 3 GB for the four maps), fits ``splprep(k=3, s=0.1)`` through the unique points of each mode, and
calls a mode off-road when any of 200 points along that spline falls outside the canvas or on a 0 pixel.
:class:`DrivableRaster` gives the same pixels: the same polygons in the same order, the same float
transform chain (clip to the map box, shift by −W/2, −H/2, clip, shift back by W/2, H/2, scale by
canvas / box, round to int) and the same ``cv2.fillPoly`` calls (exteriors 1, then holes 0, polygon by
polygon), but drawn only over the bounding window of the drivable pixels, in tiles of rows (so the
transient canvas stays under ``tile_bytes``), and kept as bits: 1/8 of a byte per pixel, and nothing for
the empty part of the map. Outside the window every pixel of the devkit's mask is 0 too, because a
filled polygon never leaves the bounding box of its vertices.

The spline is the one call that stays per mode: FITPACK's ``splprep`` with ``s > 0`` chooses its knots
iteratively, and calling the very same routine is what makes the points, and so the pixels, identical.
Everything around it (unique points, the ≤ 3-point case, the pixel look-up) is vectorised.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from scipy import interpolate
from shapely import affinity

PIXELS_PER_METER = 10
SPLINE_POINTS = 200
SPLINE_SMOOTHING = 0.1


def _box(cx: float, cy: float, h: float, w: float) -> shapely.Polygon:
    """The devkit's ``get_patch_coord`` at angle 0: a box of width ``w``, height ``h`` centred at cx, cy."""
    return shapely.box(cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0)


def _multipolygons(geom: shapely.Geometry) -> list[shapely.Geometry]:
    """The polygons of ``geom`` as the devkit iterates them (a Polygon counts as a one-part MultiPolygon)."""
    if geom.is_empty:
        return []
    if geom.geom_type == "Polygon":
        return [shapely.MultiPolygon([geom])]
    if geom.geom_type == "MultiPolygon":
        return [geom]
    return [p for g in getattr(geom, "geoms", []) for p in _multipolygons(g)]


def pixel_polygons(
    polygons: Sequence[shapely.Geometry], map_dims: tuple[float, float] | None
) -> tuple[list[tuple[list[np.ndarray], list[np.ndarray]]], tuple[int, int] | None]:
    """Integer pixel contours ``[(exteriors, holes), …]`` of global ``polygons`` and the canvas (rows, cols).

    With ``map_dims`` (W, H) the arithmetic is the devkit's, step by step; without (a map the devkit does
    not know) the polygons are only scaled by 10 px/m and the canvas is unbounded (``None``).
    """
    if map_dims is None:
        scaled = [affinity.scale(p, PIXELS_PER_METER, PIXELS_PER_METER, origin=(0, 0)) for p in polygons]
        parts = [mp for s in scaled for mp in _multipolygons(s)]
        canvas = None
    else:
        w, h = map_dims
        canvas = tuple(np.round(np.array((h, w)) * PIXELS_PER_METER).astype(np.int32).tolist())
        glob_patch, local_patch = _box(w / 2, h / 2, h, w), _box(0.0, 0.0, h, w)
        parts = []
        for polygon in polygons:  # _get_layer_polygon: clip, (rotate by 0: identity), centre
            clipped = polygon.intersection(glob_patch)
            if clipped.is_empty:
                continue
            local = affinity.affine_transform(clipped, [1.0, 0.0, 0.0, 1.0, -w / 2, -h / 2])
            for mp in _multipolygons(local):  # _polygon_geom_to_mask: clip, shift to the corner, scale
                again = mp.intersection(local_patch)
                if again.is_empty:
                    continue
                again = affinity.affine_transform(again, [1.0, 0.0, 0.0, 1.0, -0.0 + w / 2.0, -0.0 + h / 2.0])
                again = affinity.scale(again, xfact=canvas[1] / w, yfact=canvas[0] / h, origin=(0, 0))
                if again.geom_type == "Polygon":
                    again = shapely.MultiPolygon([again])
                parts.append(again)

    def ints(coords: object) -> np.ndarray:
        return np.array(coords).round().astype(np.int32)

    contours = []
    for mp in parts:
        if mp.is_empty:
            continue
        geoms = list(mp.geoms)
        contours.append(
            ([ints(p.exterior.coords) for p in geoms], [ints(r.coords) for p in geoms for r in p.interiors])
        )
    return contours, canvas  # type: ignore[return-value]


@dataclass(frozen=True)
class DrivableRaster:
    """The devkit's drivable-area mask, kept only over ``window`` and packed 8 pixels a byte.

    ``bits[r, c // 8] >> (7 − c % 8) & 1`` is pixel (``row0 + r``, ``col0 + c``); rows are y, columns x,
    both ``int(metres · 10)`` as the devkit indexes them.
    """

    bits: np.ndarray
    row0: int
    col0: int
    rows: int
    cols: int
    #: (rows, cols) of the devkit's full canvas; ``None``: unbounded (a map the devkit does not know).
    canvas: tuple[int, int] | None

    @classmethod
    def build(
        cls,
        polygons: Sequence[shapely.Geometry],
        map_dims: tuple[float, float] | None,
        tile_bytes: int = 1 << 26,
    ) -> DrivableRaster:
        """Rasterise global drivable ``polygons`` (in the devkit's record order) as the devkit does."""
        import cv2

        contours, canvas = pixel_polygons(polygons, map_dims)
        if not contours:
            return cls(np.zeros((0, 0), np.uint8), 0, 0, 0, 0, canvas)
        allpts = np.concatenate([e for ext, _ in contours for e in ext])
        lo, hi = allpts.min(0), allpts.max(0)  # (x, y) = (col, row)
        col0, row0 = int(lo[0]), int(lo[1])
        col1, row1 = int(hi[0]) + 1, int(hi[1]) + 1
        if canvas is not None:
            col0, row0 = max(col0, 0), max(row0, 0)
            col1, row1 = min(col1, canvas[1]), min(row1, canvas[0])
        cols, rows = max(col1 - col0, 0), max(row1 - row0, 0)
        tile = max(1, tile_bytes // max(cols, 1))
        packed = []
        for r in range(row0, row0 + rows, tile):
            h = min(tile, row0 + rows - r)
            mask = np.zeros((h, cols), np.uint8)
            shift = np.array([col0, r], np.int32)
            for exteriors, holes in contours:  # the devkit's mask_for_polygons, polygon by polygon
                cv2.fillPoly(mask, [e - shift for e in exteriors], 1)
                cv2.fillPoly(mask, [i - shift for i in holes], 0)
            packed.append(np.packbits(mask, axis=1))
        bits = np.concatenate(packed) if packed else np.zeros((0, (cols + 7) // 8), np.uint8)
        return cls(bits, row0, col0, rows, cols, canvas)

    @property
    def nbytes(self) -> int:
        return int(self.bits.nbytes)

    def drivable(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bool per point (global metres): on a drivable pixel of the devkit's mask (inside its canvas)."""
        row = (np.asarray(y, np.float64) * PIXELS_PER_METER).astype("int")
        col = (np.asarray(x, np.float64) * PIXELS_PER_METER).astype("int")
        r, c = row - self.row0, col - self.col0
        ok = (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)
        if self.canvas is not None:
            ok &= (row >= 0) & (row < self.canvas[0]) & (col >= 0) & (col < self.canvas[1])
        out = np.zeros(row.shape, bool)
        rr, cc = r[ok], c[ok]
        out[ok] = ((self.bits[rr, cc >> 3] >> (7 - (cc & 7))) & 1) == 1
        return out


def unique_in_order(modes: np.ndarray) -> np.ndarray:
    """(M, F) bool: the first occurrence of each distinct point of every mode (M, F, 2), exact equality,
    as the devkit's ``interpolate_path`` keeps them (a set of tuples, in order)."""
    eq = (modes[:, :, None, :] == modes[:, None, :, :]).all(-1)  # (M, F, F)
    earlier = np.tril(np.ones(eq.shape[1:], bool), -1)  # j < i
    return ~(eq & earlier).any(-1)


def devkit_paths(modes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points the devkit tests for each global-frame mode (M, F, 2): the concatenated (x, y) (P, 2) and
    the mode of each point (P,). A mode with more than 3 unique points gives 200 points of
    ``splev(linspace(0, 1, 200), splprep(unique, k=3, s=0.1))``; one with ≤ 3 its unique points."""
    modes = np.asarray(modes, np.float64)
    keep = unique_in_order(modes)
    count = keep.sum(-1)
    u = np.linspace(0, 1, SPLINE_POINTS)
    pts, owner = [], []
    few = np.flatnonzero(count <= 3)
    if few.size:
        m, f = np.nonzero(keep[few])
        pts.append(modes[few][m, f])
        owner.append(few[m])
    for i in np.flatnonzero(count > 3):  # FITPACK, as the devkit calls it (see the module docstring)
        unique = modes[i][keep[i]]
        with warnings.catch_warnings():  # FITPACK's "s too small" note: the devkit gets the same spline
            warnings.simplefilter("ignore", RuntimeWarning)
            tck, _ = interpolate.splprep([unique[:, 0], unique[:, 1]], k=3, s=SPLINE_SMOOTHING)
        x, y = interpolate.splev(u, tck)
        pts.append(np.stack([x, y], -1))
        owner.append(np.full(SPLINE_POINTS, i))
    if not pts:
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    return np.concatenate(pts), np.concatenate(owner)


def offroad_modes(modes_global: np.ndarray, raster: DrivableRaster) -> np.ndarray:
    """(…) bool: True where the devkit's ``OffRoadRate`` calls a mode (…, F, 2, global frame) off-road."""
    modes = np.asarray(modes_global, np.float64)
    flat = modes.reshape(-1, *modes.shape[-2:])
    pts, owner = devkit_paths(flat)
    off = np.bincount(owner, weights=~raster.drivable(pts[:, 0], pts[:, 1]), minlength=flat.shape[0])
    return (off > 0).reshape(modes.shape[:-2])
