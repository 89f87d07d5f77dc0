# Fault-free at 120 km/h (the speed sweep of the accuracy table and the detection matrix).
name: fault-free-120kmh
description: 120 km/h, 3000 m straight, FRA class 5 irregularities, nominal vehicle
config: ../locomon.yaml
speed_kmh: 120
direction: end1_leading          # bogie A leads
route:
  - straight: 3000
track_class: 5
seed: 1
sample_rate_hz: 1000
faults: []
