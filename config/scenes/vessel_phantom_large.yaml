# The paper's phantom twice as wide and long (120 x 120 x 60 mm): contact anywhere on a larger skin.
name: vessel_phantom_large
probe: ../probes/L11-5v.yaml
seed: 20251
phantom:
  size_x_mm: 120
  size_y_mm: 120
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
friction:
  tau0_kPa: 0.5
  alpha: 0.3
mesh:
  # Four times the skin of the 60 mm phantom: at the default 1.5 mm level its stiffness has 232k DOFs
  # (factorisation about 60 s, 0.36 s per frame of field recovery, 3.9 GB); coarse keeps a frame real-time.
  level: coarse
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
