# The paper's phantom: a 60 mm cube of soft tissue with a hollow vessel along y.
name: vessel_phantom
probe: ../probes/L11-5v.yaml
seed: 20251
phantom:
  size_x_mm: 60
  size_y_mm: 60
  depth_mm: 60
  tissue: soft_tissue
inclusions:
  - type: hollow_cylinder
    name: vessel
    center_mm: [0, 0, -12]
    axis: [0, 1, 0]
    outer_diameter_mm: 6
    inner_diameter_mm: 4
    tissue: vessel_wall
    lumen_tissue: lumen
materials:
  soft_tissue: {youngs_modulus_kPa: 20, poisson_ratio: 0.45, echogenicity: 1.0}
  vessel_wall: {youngs_modulus_kPa: 100, poisson_ratio: 0.45, echogenicity: 2.0}
  lumen: {void: true, echogenicity: 0.0}
scatterers:
  density_per_mm3: 20
  cell_size_mm: 1.0
acquisition:
  plane_waves: 21
  steering_deg: [-10, 10]
  dynamic_range_dB: 40
  crop_x_mm: [-15, 15]
  crop_z_mm: [0, 20]
  pixel_size_mm: 0.1
  speed_of_sound_m_s: 1540
  sampling_factor: 4
  attenuation_dB_cm_MHz: 0.5
  receive_f_number: 1.5
  elevation_slab_mm: 5
  preset: fast
  # Display, as on a scanner: 0 dB is the mean envelope of unit-echogenicity speckle at 20 /mm^3 at the
  # elevation focus without attenuation, shown 20 dB below white. The attenuation (0.5 dB/cm/MHz, ~14 dB
  # two-way at the focus) is made up by the gain; the TGC evens out the rest along depth.
  gain_dB: 14
  tgc_depths_mm: [0, 10, 20]
  tgc_gains_dB: [0, 0, 2]
  normalize_per_frame: false
friction:
  tau0_kPa: 0.5
  alpha: 0.3
mesh:
  level: default
effects:
  deformation: auto
  friction: auto
  fov_expansion: auto
  elevation: auto
  attenuation: auto
  compounding: auto
coupling:
  gel_thickness_mm: 1.0  # elements image through tissue within this of the face; 0: contact only
tracker_to_phantom:
  translation_mm: [0, 0, 0]
  rotation_wxyz: [1, 0, 0, 0]
