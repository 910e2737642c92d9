"""sumo-uasmpc: how predictor uncertainty calibration changes closed-loop planning (UA-SMPC in SUMO).

Importing the package never imports libsumo, CasADi or torch; each lives behind its own module
(``sumo_uasmpc.sumo``, ``sumo_uasmpc.planning.uasmpc``, ``sumo_uasmpc.prediction``).
"""

__version__ = "0.1.0"
