"""Says where the world's dirt is left: on floor the head never passed, passed once or more,
and in the band along obstacles or the interior.

Read from the simulator's truth (the dirt per fine cell and the head's passes counted by
:class:`controller.sim.dirt.DirtField`), never shown to a controller.  The band is the floor
whose cells lie within ``band_m`` (10 cm) of a solid cell or a drop-off: what a robot that
keeps a margin from obstacles leaves, and what edge cleaning has to answer for.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from controller.sim.world import World

BAND_M = 0.10


def obstacle_band(world: World, band_m: float = BAND_M) -> npt.NDArray[np.bool_]:
    """Free floor cells whose centre lies within ``band_m`` of a solid or drop-off cell's
    edge (padded grid)."""
    if not band_m >= 0:
        raise ValueError(f"band_m must be >= 0 m, got {band_m!r}")
    blocked = world.occupied | world.cliff
    # Centre to the nearest blocked centre, less half a cell: centre to that cell's edge
    # (exact along the grid's axes, the case of walls and machines).
    d = ndimage.distance_transform_edt(~blocked) * world.resolution - 0.5 * world.resolution
    out: npt.NDArray[np.bool_] = ~blocked & (d <= band_m + 1e-9)
    return out


@dataclass(frozen=True)
class WhereLeft:
    """Dirt left on the cleanable floor (units, and fractions of ``total``) by how often the
    head passed and by band, with the floor's shares."""

    total: float  # the reference the fractions are of (dirt on the floor at the start)
    left: float
    never: float  # on cells the head never passed
    once: float
    more: float  # passed twice or more
    band: float  # within BAND_M of an obstacle
    interior: float
    floor_never_frac: float  # of the cleanable floor
    floor_once_frac: float
    floor_band_frac: float
    band_never: float  # on band cells never passed

    def fractions(self) -> dict[str, float]:
        """Each amount over ``total`` (0 when nothing lay on the floor)."""
        t = self.total
        keys = ("left", "never", "once", "more", "band", "interior", "band_never")
        return {f"{k}_frac": (getattr(self, k) / t if t > 0 else 0.0) for k in keys}

    def as_dict(self) -> dict[str, float]:
        return {**asdict(self), **self.fractions()}


def where_left(
    world: World,
    cleanable: npt.NDArray[np.bool_],
    band: npt.NDArray[np.bool_],
    total: float,
) -> WhereLeft:
    """Where the dirt on ``cleanable`` lies now, by the head's passes since the field's
    :meth:`~controller.sim.dirt.DirtField.restart_passes`; fractions are of ``total``."""
    d = world.dirt
    if cleanable.shape != d.amount.shape or band.shape != d.amount.shape:
        raise ValueError(f"masks must match the dirt grid {d.amount.shape}")
    amount = np.where(cleanable, d.amount, 0.0)
    p = d.passes
    never, once = cleanable & (p == 0), cleanable & (p == 1)
    area = max(int(cleanable.sum()), 1)
    return WhereLeft(
        total=float(total),
        left=float(amount.sum()),
        never=float(amount[never].sum()),
        once=float(amount[once].sum()),
        more=float(amount[cleanable & (p >= 2)].sum()),
        band=float(amount[band].sum()),
        interior=float(amount[~band].sum()),
        floor_never_frac=float(never.sum()) / area,
        floor_once_frac=float(once.sum()) / area,
        floor_band_frac=float((cleanable & band).sum()) / area,
        band_never=float(amount[band & never].sum()),
    )
