# loco-0002 (config/vehicles/loco-0002.yaml), as ../traction-braking.yaml: Speed profile: accelerate, cruise, brake (loads the traction rods and motor links), end 2 leading.
name: loco-0002 traction-braking
description: 40 -> 100 km/h at 0.5 m/s^2, cruise, brake to 40 km/h at 0.7 m/s^2; bogie B leads
config: ../../vehicles/loco-0002.yaml
speed_profile: [[0, 40], [33.3, 100], [53.3, 100], [77.1, 40], [90, 40]]
direction: end2_leading
route:
  - straight: 2500
track_class: 5
seed: 4
duration_s: 90
