"""The health vector H_i = <sigma_nav, sigma_prop, sigma_comm> as the companion sees it (paper Eq. 1).

The FMU owns the derivation (fmu_gateway); the companion only reads it. `as_health` accepts what a
reader may hand over (enum members of another package, names, ints) so that the SMI port and tests
need not share one enum class with this module.
"""

from __future__ import annotations

import enum
from typing import Any, NamedTuple

from swarm_proto.smi import Sigma  # the DBC's SigmaNav/Prop/Comm table, ordered by severity


class Health(NamedTuple):
    nav: Sigma = Sigma.NOMINAL
    prop: Sigma = Sigma.NOMINAL
    comm: Sigma = Sigma.NOMINAL

    @property
    def worst(self) -> Sigma:
        return max(self.nav, self.prop, self.comm)

    @property
    def nominal(self) -> bool:
        return self.worst == Sigma.NOMINAL

    def names(self) -> list[str]:
        return [s.name for s in self]


NOMINAL_HEALTH = Health()


def as_sigma(value: Any) -> Sigma:
    """A Sigma from a Sigma, an int, a name ("DEGRADED"), or any enum whose name or value fits."""
    if isinstance(value, Sigma):
        return value
    if isinstance(value, str):
        return Sigma[value.strip().upper()]
    if isinstance(value, enum.Enum):
        try:
            return Sigma[value.name.upper()]
        except KeyError:
            return Sigma(int(value.value))
    return Sigma(int(value))


def as_health(value: Any) -> Health:
    """A Health from a Health, a 3-sequence (nav, prop, comm) or an object with nav/prop/comm fields."""
    if isinstance(value, Health):
        return value
    for names in (("nav", "prop", "comm"), ("sigma_nav", "sigma_prop", "sigma_comm")):
        if all(hasattr(value, n) for n in names):
            return Health(*(as_sigma(getattr(value, n)) for n in names))
    nav, prop, comm = value
    return Health(as_sigma(nav), as_sigma(prop), as_sigma(comm))
