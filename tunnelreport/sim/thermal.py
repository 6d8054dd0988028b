"""Lining temperature field (kelvin) in surface coordinates, with the cold water-inlet anomalies.

The lining of a deep tunnel sits near the annual mean ground temperature and varies slowly:
``mean_k`` (285 K ~ 12 C) +- ``amplitude_s_k`` along the tunnel (value noise, ~25 m wavelength) and a
gradient up the ring (warmer towards the crown, where warm air collects). Wet inlet patches are
colder by their ``thermal_offset_k`` at the centre, with a Gaussian falloff (0.25 x at the edge)
and a weaker cold streak (shared/notes/defects.md: evaporative cooling, 0.5-3 K).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tunnelreport.geometry.tunnel import Region, Tunnel
from tunnelreport.sim import kernels as K
from tunnelreport.sim.defects import DefectSet


@dataclass(frozen=True)
class ThermalField:
    mean_k: float = 285.0
    amplitude_s_k: float = 1.0  # smooth variation along s (+- K)
    wavelength_s_m: float = 25.0
    crown_excess_k: float = 0.5  # warmer at the crown than at the wall bases
    floor_offset_k: float = -0.3
    catenary_k: float = 284.5  # the wire sits in the air stream, near air temperature
    seed: int = 0

    def pack(self, tunnel: Tunnel) -> np.ndarray:
        p = tunnel.profile
        floor_u = 0.5 * (p.lining_length + p.perimeter)
        return np.array([self.mean_k, self.amplitude_s_k, self.wavelength_s_m, self.crown_excess_k, p.u_crown,
                         self.floor_offset_k, self.catenary_k, float((self.seed * 40503 + 7) % (1 << 40)), floor_u],
                        np.float64)

    @classmethod
    def for_tunnel(cls, tunnel: Tunnel) -> ThermalField:
        return cls(seed=int(tunnel.spec.seed))


def temperature_k(tunnel: Tunnel, s, u, defects: DefectSet | None = None, field: ThermalField | None = None,
                  region: Region | int | None = None) -> np.ndarray:
    """Temperature (K, float64) at surface coordinates (s, u) (arrays of one shape).

    ``region`` defaults to the region of u on the ring; ``defects`` adds the inlet anomalies.
    """
    fld = field or ThermalField.for_tunnel(tunnel)
    s, u = np.broadcast_arrays(np.asarray(s, np.float64), np.asarray(u, np.float64))
    rg = tunnel.region_at_u(u) if region is None else np.full(s.shape, int(region))
    rg = np.broadcast_to(np.asarray(rg, np.int64), s.shape)
    ds = defects or DefectSet(tunnel.spec.name, 0, (0.0, tunnel.length), tunnel.profile.perimeter)
    pk = ds.packed
    out = np.empty(s.size, np.float64)
    t = np.ones(s.size)
    K.shade_thermal(t, np.ascontiguousarray(s.ravel()), np.ascontiguousarray(u.ravel()),
                    np.ascontiguousarray(rg.ravel()), fld.pack(tunnel), pk.grid, pk.inlet_cell_start,
                    pk.inlet_cell_items, pk.inlets, out)
    return out.reshape(s.shape)
