format: 1
name: four_way_signalized
layout: four_way_signalized
maneuver: left
geometry: {lanes: 1, speed_m_s: 13.89, approach_length_m: 200.0, signalized: true, pedestrian_crossings: true}
density: {level: medium, value: 200.0, unit: veh/h/lane}
pedestrians: {value: 100.0, unit: persons/h/crossing}
seed: 2
ego:
  route: [S2C, C2W]
  depart_s: 30.0
  time_limit_s: 120.0
traffic:
  window_s: [0.0, 150.0]
  vehicles: 32
  vehicles_by_class: {bicycle: 2, car: 26, motorcycle: 3, truck: 1}
  persons: 16
  vehicles_by_source: {N2C: 8, E2C: 8, S2C: 8, W2C: 8}
files:
  net: network.net.xml
  routes: [traffic.rou.xml]
  sources: [network.edg.xml, network.nod.xml, network.tll.xml]
sumo_version: 1.28.0
