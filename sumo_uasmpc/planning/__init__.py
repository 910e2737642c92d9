"""UA-SMPC planning: exact chance-constrained keep-out geometry, reference paths, the solver."""
