"""Everything that talks to SUMO. Only ``bridge`` imports libsumo, and only when a simulation
starts, so importing this package never fails without SUMO."""
