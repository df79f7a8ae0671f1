# A forearm cross-section from a label volume (made here: `deformus anatomy forearm`), probed from the volar
# side. The limb lies along y; the skin is curved across x. Materials are literature values; soft tissues use
# Poisson's ratio 0.45 like the vessel phantom (nu >= 0.49 needs quadratic elements, ~8x the unknowns).
name: forearm
probe: ../probes/L11-5v.yaml
seed: 20252
phantom:
  label_volume:
    file: forearm.nii.gz  # 0.5 mm voxels, 54 x 60 x 44 mm
    labels: {0: air, 1: skin, 2: fat, 3: muscle, 4: artery, 5: vein, 6: cortical_bone, 7: bone_marrow}
materials:
  # Skin (epidermis + dermis) in vivo, small strain: 0.1-1 MPa (Liang & Boppart 2010, IEEE TBME 57:953;
  # Pailler-Mattei et al. 2008, Med Eng Phys 30:599). Bright dermis.
  skin: {youngs_modulus_kPa: 130, poisson_ratio: 0.45, echogenicity: 1.5}
  # Subcutaneous fat: 1-20 kPa (Samani et al. 2007, Phys Med Biol 52:1565: 3.25 kPa; Comley & Fleck 2010,
  # Int J Solids Struct 47:2982). Hypoechoic with bright septa, here a uniform low echogenicity.
  fat: {youngs_modulus_kPa: 8, poisson_ratio: 0.45, echogenicity: 0.4}
  # Relaxed skeletal muscle across the fibres: shear modulus 3-10 kPa by shear-wave elastography (Gennisson
  # et al. 2010, Ultrasound Med Biol 36:789), E = 3 mu ~ 10-30 kPa.
  muscle: {youngs_modulus_kPa: 25, poisson_ratio: 0.45, echogenicity: 0.8}
  # Radial artery: blood at ~13 kPa (100 mmHg) transmural pressure keeps it round under a probe; modelled as
  # a solid, anechoic lumen a few times stiffer than muscle (a linear stand-in for the pressure).
  artery: {youngs_modulus_kPa: 80, poisson_ratio: 0.45, echogenicity: 0.0}
  # Superficial vein: collapses under the probe (the compression test): a void.
  vein: {void: true, echogenicity: 0.0}
  # Cortical bone: E 17-20 GPa (Reilly & Burstein 1975, J Biomech 8:393), nu 0.3; its surface is a strong
  # reflector (acoustic impedance ~7 MRayl against ~1.6 for soft tissue): a bright boundary, and nothing
  # behind it echoes (shadowing: tissue beyond it along the beam is silent).
  cortical_bone: {youngs_modulus_kPa: 1.8e7, poisson_ratio: 0.3, echogenicity: 8.0, shadowing: true}
  # Medullary canal: enclosed by the cortex, carried as stiff as it; sound does not reach it (anechoic).
  bone_marrow: {youngs_modulus_kPa: 1.8e7, poisson_ratio: 0.3, echogenicity: 0.0, shadowing: true}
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
  gain_dB: 14
  tgc_depths_mm: [0, 10, 20]
  tgc_gains_dB: [0, 0, 2]
friction:
  tau0_kPa: 0.5
  alpha: 0.3
mesh:
  level: default
coupling:
  # The 38 mm face spans a curved skin (radius ~46 mm at the top): plenty of gel couples its ends.
  gel_thickness_mm: 4.0
