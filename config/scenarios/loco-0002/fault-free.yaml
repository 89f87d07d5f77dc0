# loco-0002 (config/vehicles/loco-0002.yaml), as ../fault-free.yaml: The paper's demonstration run (Liu & Bevan 2025, section 5.1) without faults.
name: loco-0002 fault-free
description: 100 km/h, 3000 m straight, FRA class 5 irregularities, nominal vehicle
config: ../../vehicles/loco-0002.yaml
speed_kmh: 100
direction: end1_leading          # bogie A leads
route:
  - straight: 3000
track_class: 5
seed: 1
sample_rate_hz: 1000
faults: []
