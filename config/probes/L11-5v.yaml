# Verasonics L11-5v linear array (values as pymust's getparam('L11-5v')).
name: L11-5v
elements: 128
pitch_mm: 0.30
element_width_mm: 0.27
center_frequency_MHz: 7.6
fractional_bandwidth: 0.77
element_height_mm: 5.0
elevation_focus_mm: 18.0
# Rigid housing used for contact: a rounded rectangular cuboid.
face_length_mm: 38.4
face_width_mm: 5.0
fillet_radius_mm: 2.0
body_height_mm: 30.0
imaging_depth_mm: 40.0
