# The two default scenarios (`scenario.name: four_way_priority` / `four_way_signalized`): entries
# of the one scenario generator, shipped as the folders networks/<name>/. After a change to the
# generator, regenerate them (byte-identical when nothing changed; a test checks they are up to date):
#   python -m sumo_uasmpc generate --suite configs/suites/defaults.yaml --out networks --force
# Both: the ego turns left from the south (minor) arm, medium density (200 veh/h per approach
# lane; the minor approaches of the priority junction carry half), a fixed traffic seed.
name: defaults
description: the default scenarios, a left turn from the minor arm at a priority junction and at a signal
scenarios:
  - {name: four_way_priority, layout: four_way_priority, maneuver: left, density: medium, seed: 4}
  - {name: four_way_signalized, layout: four_way_signalized, maneuver: left, density: medium, seed: 2}
