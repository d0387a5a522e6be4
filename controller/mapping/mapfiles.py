"""Reading and writing map files (ROS map_server YAML + PGM/PNG, MovingAI
``.map``, IPA floor-plan PNG) — the file I/O around planner.mapformats' pure parsers.

Occupancy arrays here keep image order: row 0 is the top row of the map (ROS's
``OccupancyGrid.data`` is bottom-up; we flip only at the ROS boundary, i.e. never, since the
PGM is top-down too).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt

from planner.grid import Grid
from planner.mapformats import (
    RosMapMeta,
    occupancy_from_pgm,
    parse_movingai,
    parse_pgm,
    parse_ros_yaml,
)
from planner.raster import from_occupancy

IPA_RESOLUTION_M = 0.05
"""IPA test maps are 0.05 m per pixel (ipa_room_exploration's evaluation code)."""

IPA_FREE_MIN = 250
"""A floor-plan pixel is free when its grey value is at least this (the IPA maps use 255 for
free, and their map_saver-style scans 254)."""

# map_saver's integer thresholds and bytes (docs/map-format.md §4).
SAVER_FREE_MAX = 25
SAVER_OCCUPIED_MIN = 65
BYTE_FREE, BYTE_OCCUPIED, BYTE_UNKNOWN = 254, 0, 205


def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise FileNotFoundError(f"map file not found: {path}")
    return path.read_bytes()


def _read_image(path: Path) -> npt.NDArray[np.uint8]:
    """An image file as uint8 (H, W) or (H, W, C), row 0 at the top."""
    data = _read_bytes(path)
    if data[:2] in (b"P5", b"P2"):
        try:
            return parse_pgm(data)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from exc
    import matplotlib.image as mpimg

    try:
        img = mpimg.imread(path)
    except Exception as exc:  # matplotlib/Pillow raise many types for a bad image
        raise ValueError(f"{path}: cannot read image: {exc}") from exc
    arr = np.asarray(img)
    if arr.dtype.kind == "f":
        # matplotlib returns PNGs as floats in [0, 1]; map_server works in 0..255.
        arr = np.rint(arr * 255.0)
    out: npt.NDArray[np.uint8] = arr.astype(np.uint8)
    return out


def load_ros_map(
    path: str | Path,
) -> tuple[npt.NDArray[np.int8], float, tuple[float, float, float]]:
    """Load a map_server YAML and its image: (occupancy int8 (H, W) with -1 unknown, 0 free,
    100 occupied, row 0 at the top; resolution m/px; origin (x, y, yaw) of the lower-left
    pixel)."""
    p = Path(path)
    text = _read_bytes(p).decode("utf-8", errors="replace")
    try:
        meta: RosMapMeta = parse_ros_yaml(text)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from exc
    image = Path(meta.image)
    if not image.is_absolute():
        image = p.parent / image  # map_server resolves it relative to the YAML
    img = _read_image(image)
    try:
        occ = occupancy_from_pgm(img, meta)
    except ValueError as exc:
        raise ValueError(f"{image}: {exc}") from exc
    return occ, meta.resolution, meta.origin


def save_ros_map(
    path_yaml: str | Path,
    occupancy: npt.ArrayLike,
    resolution: float,
    origin: tuple[float, float] | tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Path:
    """Write ``<stem>.yaml`` + ``<stem>.pgm`` exactly as map_saver does (P5, free 254,
    occupied 0, unknown 205, trinary 0.65 / 0.196). Returns the PGM path."""
    p = Path(path_yaml)
    occ = np.asarray(occupancy)
    if occ.ndim != 2 or occ.shape[0] < 1 or occ.shape[1] < 1:
        raise ValueError(f"occupancy must be a non-empty 2-D array, got shape {occ.shape}")
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be in (0, inf) m/px, got {resolution}")
    if len(origin) not in (2, 3) or not all(math.isfinite(v) for v in origin):
        raise ValueError(f"origin must be finite (x, y) or (x, y, yaw), got {origin}")
    o = occ.astype(np.int64)
    if o.min() < -1 or o.max() > 100:
        raise ValueError("occupancy values must be in [-1, 100]")
    img = np.full(o.shape, BYTE_UNKNOWN, dtype=np.uint8)
    img[(o >= 0) & (o <= SAVER_FREE_MAX)] = BYTE_FREE
    img[o >= SAVER_OCCUPIED_MIN] = BYTE_OCCUPIED
    h, w = len(img), len(img[0])
    pgm = p.with_suffix(".pgm")
    header = f"P5\n# CREATOR: map_saver.cpp {resolution:.3f} m/pix\n{w} {h}\n255\n"
    pgm.write_bytes(header.encode("ascii") + img.tobytes())
    yaw = float(origin[2]) if len(origin) == 3 else 0.0
    p.write_text(
        f"image: {pgm.name}\n"
        f"resolution: {resolution:f}\n"
        f"origin: [{float(origin[0]):f}, {float(origin[1]):f}, {yaw:f}]\n"
        "negate: 0\n"
        "occupied_thresh: 0.65\n"
        "free_thresh: 0.196\n\n"
    )
    return pgm


def load_floorplan_png(path: str | Path) -> npt.NDArray[np.bool_]:
    """Free-pixel mask of an IPA floor-plan PNG: grey (mean of colour channels; alpha ignored)
    >= IPA_FREE_MIN is free, anything else is not."""
    p = Path(path)
    img = _read_image(p).astype(np.float64)
    if img.ndim == 3:
        channels = img.shape[2]
        colour = img[:, :, : 3 if channels >= 3 else 1]
        grey = colour.mean(axis=2)
    else:
        grey = img
    mask: npt.NDArray[np.bool_] = grey >= IPA_FREE_MIN
    return mask


def load_grid(path: str | Path, cell_size: float = 0.4, robot_radius: float = 0.17) -> Grid:
    """A cleaning grid from a map file, by suffix: ``.yaml``/``.yml`` (ROS map_server; free =
    occupancy 0), ``.map`` (MovingAI; one map cell per cleaning cell, ``cell_size`` sets its
    size), ``.png`` (IPA floor plan at 0.05 m/px)."""
    p = Path(path)
    suffix = p.suffix.lower()
    try:
        if suffix in (".yaml", ".yml"):
            occ, res, origin = load_ros_map(p)
            return from_occupancy(occ == 0, res, origin[:2], cell_size, robot_radius)
        if suffix == ".map":
            text = _read_bytes(p).decode("utf-8", errors="replace")
            return parse_movingai(text, cell_size=cell_size)
        if suffix == ".png":
            free = load_floorplan_png(p)
            return from_occupancy(free, IPA_RESOLUTION_M, (0.0, 0.0), cell_size, robot_radius)
    except ValueError as exc:
        if str(p) in str(exc):
            raise
        raise ValueError(f"{p}: {exc}") from exc
    raise ValueError(f"{p}: unknown map format {suffix!r} (expected .yaml, .yml, .map or .png)")
