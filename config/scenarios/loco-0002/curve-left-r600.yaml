# loco-0002 (config/vehicles/loco-0002.yaml), as ../curve-left-r600.yaml: A left-hand curve with clothoid transitions and cant, for curving and quasi-static checks.
name: loco-0002 curve-left-r600
description: 100 km/h through a 600 m left curve, 100 mm cant, 60 m transitions, FRA class 5
config: ../../vehicles/loco-0002.yaml
speed_kmh: 100
direction: end1_leading
route:
  - straight: 100
  - curve: {radius_m: 600, cant_mm: 100, length_m: 300, transition_m: 60, direction: left}
  - straight: 200
track_class: 5
seed: 3
