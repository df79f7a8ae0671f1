# Untilted presses on the top of the forearm (config/scenes/forearm.yaml), 0 to 4 mm in 1 mm steps: the skin
# there is 0.59 mm below the phantom frame's z = 0 (the limb's highest point is at y = -30 mm).
frame_id: phantom
poses:
- {stamp_s: 0.0, position_mm: [0, 0, -0.59], orientation_wxyz: [0, 1, 0, 0]}
- {stamp_s: 0.1, position_mm: [0, 0, -1.59], orientation_wxyz: [0, 1, 0, 0]}
- {stamp_s: 0.2, position_mm: [0, 0, -2.59], orientation_wxyz: [0, 1, 0, 0]}
- {stamp_s: 0.3, position_mm: [0, 0, -3.59], orientation_wxyz: [0, 1, 0, 0]}
- {stamp_s: 0.4, position_mm: [0, 0, -4.59], orientation_wxyz: [0, 1, 0, 0]}
