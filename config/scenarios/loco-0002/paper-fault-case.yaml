# loco-0002 (config/vehicles/loco-0002.yaml), as ../paper-fault-case.yaml: The paper's fault case (section 5.2): all faults on the leading bogie from t = 0.
# Travelling toward end 1, so bogie A leads.
name: loco-0002 paper-fault-case
description: 100 km/h, 3000 m straight, paper faults on bogie A (leading)
config: ../../vehicles/loco-0002.yaml
speed_kmh: 100
direction: end1_leading
route:
  - straight: 3000
track_class: 5
seed: 1
sample_rate_hz: 1000
faults:
  - {element: A.yaw_damper.L, scale: {c: 0.0}}
  - {element: A.yaw_damper.R, scale: {c: 0.0}}
  - {element: A.secondary_lateral_damper.F, scale: {c: 0.0}}
  - {element: A.secondary_lateral_damper.R, scale: {c: 0.0}}
  - {element: A.secondary_spring.FR, scale: {z: 2.0}}
  - {element: A.primary_spring.1R, scale: {x: 2.0, y: 2.0}}
