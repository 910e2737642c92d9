# The standard scenario suite: every layout x each of its manoeuvres x the three density
# levels, each with a fixed traffic seed. Generate all folders with
#   sumo-uasmpc generate --suite configs/suites/standard.yaml --out scenarios/standard
# Densities are veh/h per approach lane (docs/scenarios.md): urban low/medium/high =
# 100/200/300, motorway (highway_merge) 600/1000/1400. Fields per entry: name (folder),
# layout, maneuver, density, seed; optional lanes, speed [m/s], approach_length [m], time_limit [s].
name: standard
description: every layout x manoeuvre x density level, fixed seeds
scenarios:
  - {name: four_way_priority-left-low, layout: four_way_priority, maneuver: left, density: low, seed: 101}
  - {name: four_way_priority-left-medium, layout: four_way_priority, maneuver: left, density: medium, seed: 102}
  - {name: four_way_priority-left-high, layout: four_way_priority, maneuver: left, density: high, seed: 103}
  - {name: four_way_priority-straight-low, layout: four_way_priority, maneuver: straight, density: low, seed: 104}
  - {name: four_way_priority-straight-medium, layout: four_way_priority, maneuver: straight, density: medium, seed: 105}
  - {name: four_way_priority-straight-high, layout: four_way_priority, maneuver: straight, density: high, seed: 106}
  - {name: four_way_priority-right-low, layout: four_way_priority, maneuver: right, density: low, seed: 107}
  - {name: four_way_priority-right-medium, layout: four_way_priority, maneuver: right, density: medium, seed: 108}
  - {name: four_way_priority-right-high, layout: four_way_priority, maneuver: right, density: high, seed: 109}
  - {name: four_way_signalized-left-low, layout: four_way_signalized, maneuver: left, density: low, seed: 110}
  - {name: four_way_signalized-left-medium, layout: four_way_signalized, maneuver: left, density: medium, seed: 111}
  - {name: four_way_signalized-left-high, layout: four_way_signalized, maneuver: left, density: high, seed: 112}
  - {name: four_way_signalized-straight-low, layout: four_way_signalized, maneuver: straight, density: low, seed: 113}
  - {name: four_way_signalized-straight-medium, layout: four_way_signalized, maneuver: straight, density: medium, seed: 114}
  - {name: four_way_signalized-straight-high, layout: four_way_signalized, maneuver: straight, density: high, seed: 115}
  - {name: four_way_signalized-right-low, layout: four_way_signalized, maneuver: right, density: low, seed: 116}
  - {name: four_way_signalized-right-medium, layout: four_way_signalized, maneuver: right, density: medium, seed: 117}
  - {name: four_way_signalized-right-high, layout: four_way_signalized, maneuver: right, density: high, seed: 118}
  - {name: t_junction-left-low, layout: t_junction, maneuver: left, density: low, seed: 119}
  - {name: t_junction-left-medium, layout: t_junction, maneuver: left, density: medium, seed: 120}
  - {name: t_junction-left-high, layout: t_junction, maneuver: left, density: high, seed: 121}
  - {name: t_junction-right-low, layout: t_junction, maneuver: right, density: low, seed: 122}
  - {name: t_junction-right-medium, layout: t_junction, maneuver: right, density: medium, seed: 123}
  - {name: t_junction-right-high, layout: t_junction, maneuver: right, density: high, seed: 124}
  - {name: roundabout-left-low, layout: roundabout, maneuver: left, density: low, seed: 125}
  - {name: roundabout-left-medium, layout: roundabout, maneuver: left, density: medium, seed: 126}
  - {name: roundabout-left-high, layout: roundabout, maneuver: left, density: high, seed: 127}
  - {name: roundabout-straight-low, layout: roundabout, maneuver: straight, density: low, seed: 128}
  - {name: roundabout-straight-medium, layout: roundabout, maneuver: straight, density: medium, seed: 129}
  - {name: roundabout-straight-high, layout: roundabout, maneuver: straight, density: high, seed: 130}
  - {name: roundabout-right-low, layout: roundabout, maneuver: right, density: low, seed: 131}
  - {name: roundabout-right-medium, layout: roundabout, maneuver: right, density: medium, seed: 132}
  - {name: roundabout-right-high, layout: roundabout, maneuver: right, density: high, seed: 133}
  - {name: arterial-left-low, layout: arterial, maneuver: left, density: low, seed: 134}
  - {name: arterial-left-medium, layout: arterial, maneuver: left, density: medium, seed: 135}
  - {name: arterial-left-high, layout: arterial, maneuver: left, density: high, seed: 136}
  - {name: arterial-straight-low, layout: arterial, maneuver: straight, density: low, seed: 137}
  - {name: arterial-straight-medium, layout: arterial, maneuver: straight, density: medium, seed: 138}
  - {name: arterial-straight-high, layout: arterial, maneuver: straight, density: high, seed: 139}
  - {name: arterial-right-low, layout: arterial, maneuver: right, density: low, seed: 140}
  - {name: arterial-right-medium, layout: arterial, maneuver: right, density: medium, seed: 141}
  - {name: arterial-right-high, layout: arterial, maneuver: right, density: high, seed: 142}
  - {name: highway_merge-merge-low, layout: highway_merge, maneuver: merge, density: low, seed: 143}
  - {name: highway_merge-merge-medium, layout: highway_merge, maneuver: merge, density: medium, seed: 144}
  - {name: highway_merge-merge-high, layout: highway_merge, maneuver: merge, density: high, seed: 145}
  - {name: highway_merge-straight-low, layout: highway_merge, maneuver: straight, density: low, seed: 146}
  - {name: highway_merge-straight-medium, layout: highway_merge, maneuver: straight, density: medium, seed: 147}
  - {name: highway_merge-straight-high, layout: highway_merge, maneuver: straight, density: high, seed: 148}
