# One secondary lateral damper of the pair failed (A.secondary_lateral_damper.F, c = 0) from t = 0: the
# pair's true mean is 0.5 of nominal; the recommended layout resolves the two dampers apart (docs/diagnosis.md).
name: one-lateral-damper-failed
description: 100 km/h, 3000 m straight, A.secondary_lateral_damper.F c = 0 from t = 0
config: ../locomon.yaml
speed_kmh: 100
direction: end1_leading
route:
  - straight: 3000
track_class: 5
seed: 1
sample_rate_hz: 1000
faults:
  - {element: A.secondary_lateral_damper.F, scale: {c: 0.0}}
