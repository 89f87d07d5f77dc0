# One yaw damper of a pair failed (A.yaw_damper.L, c = 0) from t = 0: the pair's true mean is 0.5 of
# nominal; what the pair estimate reads and how far a one-sided failure can move it (docs/diagnosis.md).
name: one-yaw-damper-failed
description: 100 km/h, 3000 m straight, A.yaw_damper.L c = 0 from t = 0
config: ../locomon.yaml
speed_kmh: 100
direction: end1_leading
route:
  - straight: 3000
track_class: 5
seed: 1
sample_rate_hz: 1000
faults:
  - {element: A.yaw_damper.L, scale: {c: 0.0}}
