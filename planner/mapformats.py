"""Parses map files' bytes or text into arrays or a cleaning grid with pure functions, for PGM
images, ROS map_server YAML (and its pixel → occupancy rule) and MovingAI ``.map`` files.

The file I/O around them is :mod:`controller.mapping.mapfiles`; row 0 is the top row, as in
:mod:`planner.grid`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from planner.grid import Grid

# -- PGM -----------------------------------------------------------------------------------
_PGM_TOKEN = re.compile(rb"(?:\s|#[^\n\r]*[\n\r])*([^\s#]+)")


def parse_pgm(data: bytes) -> npt.NDArray[np.uint8]:
    """Decode a binary (P5) or ASCII (P2) PGM into uint8 (H, W), row 0 at the top.

    Any maxval 1..65535 is accepted; values are rescaled to 0..255 (rounded), so 8-bit files
    (what map_saver writes) come back byte for byte.
    """
    if len(data) < 2 or data[:2] not in (b"P5", b"P2"):
        raise ValueError("data is not a PGM image: magic must be P5 or P2")
    magic = data[:2]
    pos = 2
    header: list[int] = []
    while len(header) < 3:
        m = _PGM_TOKEN.match(data, pos)
        if m is None:
            raise ValueError("PGM header is truncated (need width, height, maxval)")
        try:
            header.append(int(m.group(1)))
        except ValueError:
            raise ValueError(f"PGM header field {m.group(1)!r} is not an integer") from None
        pos = m.end()
    w, h, maxval = header
    if w < 1 or h < 1:
        raise ValueError(f"PGM width and height must be >= 1, got {w}x{h}")
    if not 1 <= maxval <= 65535:
        raise ValueError(f"PGM maxval must be in [1, 65535], got {maxval}")
    if magic == b"P5":
        # Exactly one whitespace byte separates the header from the raster.
        if pos >= len(data) or data[pos : pos + 1] not in (b" ", b"\n", b"\r", b"\t"):
            raise ValueError("PGM header must end with one whitespace byte before the raster")
        pos += 1
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        need = w * h * dtype.itemsize
        raster = data[pos : pos + need]
        if len(raster) < need:
            raise ValueError(f"PGM raster is truncated: {len(raster)} of {need} bytes")
        values = np.frombuffer(raster, dtype=dtype).astype(np.int64)
    else:
        tokens = data[pos:].split()
        if len(tokens) < w * h:
            raise ValueError(f"PGM raster is truncated: {len(tokens)} of {w * h} values")
        try:
            values = np.array([int(t) for t in tokens[: w * h]], dtype=np.int64)
        except ValueError:
            raise ValueError("PGM (P2) raster holds a non-integer value") from None
    if values.size and int(values.max()) > maxval:
        raise ValueError(f"PGM pixel value {int(values.max())} exceeds maxval {maxval}")
    if maxval != 255:
        values = (values * 255 + maxval // 2) // maxval
    return values.astype(np.uint8).reshape(h, w)


# -- ROS map_server YAML --------------------------------------------------------------------
@dataclass(frozen=True)
class RosMapMeta:
    """The fields of a ROS map_server YAML file (see docs/map-format.md §2)."""

    image: str
    resolution: float
    origin: tuple[float, float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: str = "trinary"


_MODES = ("trinary", "scale", "raw")


def _yaml_scalar(raw: str) -> str | float | list[str | float]:
    s = raw.strip()
    if s.startswith("[") and s.endswith("]"):
        inner = s[1:-1].strip()
        items = [] if not inner else [p.strip() for p in inner.split(",")]
        return [_yaml_number_or_str(p) for p in items]
    return _yaml_number_or_str(s)


def _yaml_number_or_str(s: str) -> str | float:
    if len(s) >= 2 and s[0] == s[-1] and s[0] in "'\"":
        return s[1:-1]
    try:
        return float(s)
    except ValueError:
        return s


def parse_ros_yaml(text: str) -> RosMapMeta:
    """Parse the flat YAML subset map_server files use (``key: value`` lines, flow lists,
    comments, quoted strings) with map_server's required keys and checks."""
    fields: dict[str, str | float | list[str | float]] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        stripped = _strip_comment(line).rstrip()
        if not stripped.strip() or stripped.strip() in ("---", "..."):
            continue
        if ":" not in stripped:
            raise ValueError(f"map YAML line {lineno} is not 'key: value': {line!r}")
        key, _, value = stripped.partition(":")
        fields[key.strip()] = _yaml_scalar(value)
    for key in ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh"):
        if key not in fields:
            raise ValueError(f"map YAML lacks the required key {key!r}")
    image = fields["image"]
    if not isinstance(image, str | float) or str(image).strip() == "":
        raise ValueError("map YAML 'image' must be a non-empty file name")
    image_s = image if isinstance(image, str) else str(fields["image"])
    resolution = _float_field(fields, "resolution")
    if not resolution > 0:
        raise ValueError(f"map YAML 'resolution' must be in (0, inf), got {resolution}")
    origin = fields["origin"]
    if not isinstance(origin, list) or len(origin) != 3:
        raise ValueError(f"map YAML 'origin' must be [x, y, yaw], got {origin!r}")
    if not all(isinstance(v, float) for v in origin):
        raise ValueError(f"map YAML 'origin' must hold three numbers, got {origin!r}")
    ox, oy, oyaw = (float(v) for v in origin)
    negate = _float_field(fields, "negate")
    if negate not in (0.0, 1.0):
        raise ValueError(f"map YAML 'negate' must be 0 or 1, got {negate}")
    occ = _float_field(fields, "occupied_thresh")
    free = _float_field(fields, "free_thresh")
    if not 0.0 <= occ <= 1.0:
        raise ValueError(f"map YAML 'occupied_thresh' must be in [0, 1], got {occ}")
    if not 0.0 <= free <= 1.0:
        raise ValueError(f"map YAML 'free_thresh' must be in [0, 1], got {free}")
    mode = fields.get("mode", "trinary")
    if mode not in _MODES:
        raise ValueError(f"map YAML 'mode' must be one of {_MODES}, got {mode!r}")
    return RosMapMeta(
        image=image_s,
        resolution=resolution,
        origin=(ox, oy, oyaw),
        negate=bool(negate),
        occupied_thresh=occ,
        free_thresh=free,
        mode=str(mode),
    )


def _strip_comment(line: str) -> str:
    # A '#' starts a comment outside quotes (YAML needs whitespace before it or line start).
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i]
    return line


def _float_field(fields: dict[str, str | float | list[str | float]], key: str) -> float:
    v = fields[key]
    if not isinstance(v, float) or not math.isfinite(v):
        raise ValueError(f"map YAML {key!r} must be a finite number, got {v!r}")
    return v


def occupancy_from_pgm(img: npt.ArrayLike, meta: RosMapMeta) -> npt.NDArray[np.int8]:
    """map_server's pixel → occupancy rule (image_loader.cpp): int8 (H, W), -1 unknown, 0 free,
    100 occupied (1..99 in ``scale`` mode, raw bytes wrapped to int8 in ``raw`` mode).

    Unlike ``nav_msgs/OccupancyGrid`` the rows are NOT flipped: row 0 stays the top row, the
    convention of :class:`Grid`. ``img`` is (H, W) grey or (H, W, C) with C channels 0..255,
    the last one being alpha when C is 2 or 4.
    """
    a = np.asarray(img)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"img must be (H, W) or (H, W, C) with C in 1..4, got {a.shape}")
    a = a.astype(np.float64)
    n_ch = a.shape[2]
    has_alpha = n_ch in (2, 4)
    avg_channels = n_ch if (meta.mode == "trinary" or not has_alpha) else n_ch - 1
    color_avg = a[:, :, :avg_channels].sum(axis=2) / avg_channels
    # map_server reads "alpha" as the raw last channel byte of any multi-channel image.
    alpha = np.ones(color_avg.shape) if n_ch == 1 else a[:, :, -1]
    if meta.negate:
        color_avg = 255.0 - color_avg
    if meta.mode == "raw":
        raw: npt.NDArray[np.int8] = (
            np.trunc(color_avg).astype(np.int64).astype(np.uint8).view(np.int8)
        )
        return raw
    occ = (255.0 - color_avg) / 255.0
    out = np.full(color_avg.shape, -1, dtype=np.int64)
    is_occ = occ > meta.occupied_thresh
    is_free = ~is_occ & (occ < meta.free_thresh)
    out[is_occ] = 100
    out[is_free] = 0
    if meta.mode == "scale":
        between = ~is_occ & ~is_free & ~(alpha < 1.0)
        ratio = (occ[between] - meta.free_thresh) / (meta.occupied_thresh - meta.free_thresh)
        out[between] = (1 + 98 * ratio).astype(np.int64)
    return out.astype(np.int8)


# -- MovingAI -------------------------------------------------------------------------------
_MOVINGAI_FREE = frozenset(".G")
_MOVINGAI_BLOCKED = frozenset("@TOWS")


def parse_movingai(text: str, cell_size: float = 0.4) -> Grid:
    """Parse a MovingAI ``.map`` (``type``/``height``/``width``/``map`` header, then the rows);
    one map cell is one cleaning cell. '.' and 'G' are free; '@', 'T', 'O', 'W', 'S' are not."""
    lines = text.splitlines()
    header: dict[str, str] = {}
    i = 0
    while i < len(lines) and lines[i].strip() != "map":
        line = lines[i].strip()
        if line:
            key, _, value = line.partition(" ")
            header[key.lower()] = value.strip()
        i += 1
    if i == len(lines):
        raise ValueError("MovingAI map lacks the 'map' line that starts the grid")
    for key in ("height", "width"):
        if key not in header:
            raise ValueError(f"MovingAI header lacks {key!r}")
    try:
        h, w = int(header["height"]), int(header["width"])
    except ValueError:
        raise ValueError("MovingAI height and width must be integers") from None
    if h < 1 or w < 1:
        raise ValueError(f"MovingAI height and width must be >= 1, got {h}x{w}")
    body = [ln.rstrip("\r") for ln in lines[i + 1 :]]
    while body and not body[-1].strip():
        body.pop()
    if len(body) != h:
        raise ValueError(f"MovingAI map declares height {h} but has {len(body)} rows")
    free = np.zeros((h, w), dtype=np.bool_)
    for r, row in enumerate(body):
        if len(row) != w:
            raise ValueError(f"MovingAI row {r} has {len(row)} cells, expected width {w}")
        bad = set(row) - _MOVINGAI_FREE - _MOVINGAI_BLOCKED
        if bad:
            raise ValueError(f"MovingAI row {r} holds unknown terrain {sorted(bad)}")
        free[r] = [ch in _MOVINGAI_FREE for ch in row]
    return Grid(free, cell_size=cell_size)
