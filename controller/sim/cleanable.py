"""Finds the floor a Create 2's vacuum inlet can pass over in a world, which coverage and dirt
left are scored on."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from controller.sim.body import FOOTPRINT
from controller.sim.world import ROBOT_RADIUS_M, World

# Half-width of the vacuum inlet (controller.sim.body.FOOTPRINT spans +-0.15 m).
INLET_HALF_M = max(abs(py) for _, py in FOOTPRINT)


def cleanable_floor(world: World, starts: Sequence[tuple[float, float]]) -> npt.NDArray[np.bool_]:
    """Fine cells some part of the inlet can pass over: floor within the inlet's half-width of a
    place the robot's centre fits, in the free space connected to one of ``starts``."""
    free = world.free_area_mask()
    res = world.resolution
    fits = ndimage.distance_transform_edt(free) * res >= ROBOT_RADIUS_M
    labels, _ = ndimage.label(fits)
    keep = set()
    for x, y in starts:
        r, c = world.cell_of(np.array([x]), np.array([y]))
        lab = int(labels[int(r[0]), int(c[0])])
        if lab == 0:
            # A docked robot's centre may sit a little closer to the wall than the lattice of
            # fitting cells: take the nearest component.
            near = ndimage.distance_transform_edt(labels == 0, return_indices=True)[1]
            lab = int(labels[near[0][int(r[0]), int(c[0])], near[1][int(r[0]), int(c[0])]])
        keep.add(lab)
    centres = np.isin(labels, sorted(keep)) & (labels > 0)
    reach = ndimage.distance_transform_edt(~centres) * res <= INLET_HALF_M + 0.5 * res
    out: npt.NDArray[np.bool_] = reach & free
    return out
