"""Federated learning across vehicles (silos).

Networks: `topology` (underlays: Gaia, NWS, GML files such as Exodus, synthetic graphs),
`overlays` (who exchanges models with whom, and the consensus matrix `A` each silo mixes with),
`cycle_time` (how long a round takes on an overlay, after Marfoq et al., NeurIPS 2020).

Training: `config` (FederationConfig), `silo` (a silo's share of the recipe, its batches),
`engines` (local steps of every silo in one process), `rounds` (the round protocol every
transport runs), `state` (resumable state), `run` (a federated run end to end: topology ->
partition -> overlay -> cycle time -> a transport). Transports: `simulator` (in process),
`distributed` (torch.distributed, one rank per silo), `flower` (Flower's Message API).
"""

from ltfed.federated.cycle_time import CycleTimeConfig, cycle_time_ms, max_cycle_mean
from ltfed.federated.overlays import OVERLAYS, Overlay, build_overlay
from ltfed.federated.topology import TOPOLOGIES, Link, Topology, from_gml, gaia, load_topology, nws, synthetic

__all__ = [
    "CycleTimeConfig", "cycle_time_ms", "max_cycle_mean",
    "OVERLAYS", "Overlay", "build_overlay",
    "TOPOLOGIES", "Link", "Topology", "from_gml", "gaia", "load_topology", "nws", "synthetic",
]
