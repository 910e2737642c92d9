format: 1
name: four_way_priority
layout: four_way_priority
maneuver: left
geometry: {lanes: 1, speed_m_s: 13.89, approach_length_m: 200.0, signalized: false, pedestrian_crossings: false}
density: {level: medium, value: 200.0, unit: veh/h/lane}
pedestrians: {value: 0.0, unit: persons/h/crossing}
seed: 4
ego:
  route: [S2C, C2W]
  depart_s: 30.0
  time_limit_s: 120.0
traffic:
  window_s: [0.0, 150.0]
  vehicles: 24
  vehicles_by_class: {bicycle: 2, car: 19, motorcycle: 2, truck: 1}
  persons: 0
  vehicles_by_source: {N2C: 4, E2C: 8, S2C: 4, W2C: 8}
files:
  net: network.net.xml
  routes: [traffic.rou.xml]
  sources: [network.edg.xml, network.nod.xml]
sumo_version: 1.28.0
