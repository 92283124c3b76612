"""Contacts between the vehicle's body and the scene, and when to report them.

The contact *geometry* comes from the physics engine in the service shell (pybullet); this module
holds the pure bookkeeping: which contacts are new, which last, and when an ``event/collision``
is due, so that the onboard failsafe hears about a hit at once and is reminded while it lasts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class Contact:
    """One contact: the obstacle touched, how deep (m) and the normal.

    ``normal`` (3,) world ENU, unit, points from the obstacle towards the vehicle; ``point``
    (3,) is the contact point on the obstacle (m, ENU).
    """

    obstacle: str
    kind: str
    depth_m: float
    normal: npt.NDArray[np.float64]
    point: npt.NDArray[np.float64]


class CollisionTracker:
    """Decide which contacts to report.

    A contact with an obstacle that was not touched at the previous check is reported at once;
    a contact that lasts is reported again every ``repeat_s`` (with its current depth).

    Parameters
    ----------
    repeat_s : reminder period while a contact lasts (s, on the caller's clock).
    """

    def __init__(self, repeat_s: float = 0.5) -> None:
        self.repeat_s = float(repeat_s)
        self._last_report: dict[str, float] = {}
        self.total = 0

    @property
    def touching(self) -> set[str]:
        """Obstacles in contact at the last :meth:`update`."""
        return set(self._last_report)

    def update(self, contacts: list[Contact], t_s: float) -> list[Contact]:
        """Feed the contacts found at time ``t_s``; returns those to report now.

        Several contact points with one obstacle collapse into the deepest.
        """
        deepest: dict[str, Contact] = {}
        for c in contacts:
            if c.obstacle not in deepest or c.depth_m > deepest[c.obstacle].depth_m:
                deepest[c.obstacle] = c
        due: list[Contact] = []
        for name, c in deepest.items():
            last = self._last_report.get(name)
            if last is None:
                self.total += 1
            if last is None or t_s - last >= self.repeat_s or t_s < last:
                due.append(c)
                self._last_report[name] = t_s
        for gone in set(self._last_report) - set(deepest):
            del self._last_report[gone]
        return due
