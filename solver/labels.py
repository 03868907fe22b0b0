"""Label ids of the synthetic pelvis and their tissue table (imported anatomies map onto these).

``TISSUES`` is the one table of what every label is: its mechanical role and material
(``scene.default_materials`` reads it) and its CT number and texture (``scene.default_hu``,
``scene.default_texture_gain``). Ids 0-8 keep their meaning from earlier scene versions.

Materials (E in kPa, nu):
- prostate 40 / 0.4 and pelvic soft tissue 1 / 0.35: Lee, Lin & Foskey (MICCAI 2008), section 3
  (prostate from Zhang et al.; tissue tuned in their verification). Every fat compartment
  takes the paper's tissue value too: fat is the paper's "pelvic tissue" (indentation of
  adipose tissue gives 1-3 kPa, e.g. Samani et al., Phys Med Biol 2007: 3.2 kPa for breast fat).
- bladder and rectal wall 10 / 0.4: an engineering default of this project (see solver/scene.py).
- skeletal muscle (obturator internus, levator ani, gluteal, pelvic floor, iliopsoas, rectus
  abdominis): by default the paper's pelvic tissue, 1 / 0.35, because the paper calibrated that
  value with the muscles inside its "pelvic tissue" (it segmented only prostate, bladder, rectum
  and bone). Passive relaxed muscle measures stiffer: shear modulus about 3 kPa by supersonic shear
  imaging (Gennisson et al., Ultrasound Med Biol 2010), E = 3 mu ~ 10 kPa: ``MUSCLE_LITERATURE``,
  which a scene can set per muscle label. With the current mesh policy (refine at every material
  jump) the literature value costs 2.5x the tets of pelvis-quick (308k against 123k at 1 voxel).
  Isotropic either way: fibre direction is not modelled.
- rectoprostatic (Denonvilliers') fascia 10 / 0.4, the wall value: in the body a 1-2 mm dense
  membrane through which the rectum pushes the prostate; here it fills the ``rectum_gap_mm`` the
  mesh needs between the driven rectal wall and the free prostate. At the tissue value (1 kPa) a
  5 mm layer is thousands of times more compliant than the membrane it stands for, and the linear
  model crushes it (det F < 0) instead of moving the prostate.
- bone: rigid (zero-displacement boundary, not meshed). Lumens (urine, rectal gas and stool):
  hollow, not meshed; their content only shows in the image.

CT numbers (HU) are typical values of contrast-free pelvic CT: fat -90 to -110, muscle 45-60,
prostate 35-50, urine 0-15, trabecular bone 200-400 with a cortex above 1000 (e.g. the
attenuation tables of Schneider et al., Phys Med Biol 2000).
"""
from __future__ import annotations

from typing import NamedTuple

OUTSIDE = 0
SOFT_TISSUE = 1
FAT = 2              # subcutaneous fat (also the generic "fat" role of imported anatomies)
PROSTATE = 3
BLADDER = 4          # bladder wall
BLADDER_LUMEN = 5    # urine
RECTUM = 6           # rectal wall
RECTUM_LUMEN = 7     # gas and stool
BONE = 8             # pubis, ischium, ilium, sacrum/coccyx, femoral heads (rigid, fixed)
MESORECTAL_FAT = 9
ISCHIORECTAL_FAT = 10
PERIPROSTATIC_FAT = 11
PELVIC_FAT = 12      # extraperitoneal pelvic fat (retropubic and paravesical spaces)
OBTURATOR_INTERNUS = 13
LEVATOR_ANI = 14
GLUTEUS = 15
PELVIC_FLOOR = 16    # urogenital diaphragm / external urethral and anal sphincters
ILIOPSOAS = 17
RECTUS_ABDOMINIS = 18
RECTOPROSTATIC_FASCIA = 19  # Denonvilliers' fascia: the layer between prostate and rectum


class Tissue(NamedTuple):
    name: str
    role: str          # elastic | rigid | lumen | outside
    E_kPa: float
    nu: float
    hu: float
    texture_gain: float = 1.0


_TISSUE = (1.0, 0.35)
_MUSCLE = _TISSUE
MUSCLE_LITERATURE = (10.0, 0.4)   # E kPa, nu: passive muscle (see above)
_WALL = (10.0, 0.4)

TISSUES: dict[int, Tissue] = {
    OUTSIDE: Tissue("outside", "outside", 1.0, 0.35, -1000.0),
    SOFT_TISSUE: Tissue("soft_tissue", "elastic", *_TISSUE, 40.0),
    FAT: Tissue("fat", "elastic", *_TISSUE, -105.0, 1.5),
    PROSTATE: Tissue("prostate", "elastic", 40.0, 0.4, 42.0),
    BLADDER: Tissue("bladder", "elastic", *_WALL, 38.0),
    BLADDER_LUMEN: Tissue("bladder_lumen", "lumen", 1.0, 0.35, 8.0, 0.3),
    RECTUM: Tissue("rectum", "elastic", *_WALL, 42.0),
    RECTUM_LUMEN: Tissue("rectum_lumen", "lumen", 1.0, 0.35, 20.0, 2.0),
    BONE: Tissue("bone", "rigid", 1.0e7, 0.3, 300.0, 6.0),
    MESORECTAL_FAT: Tissue("mesorectal_fat", "elastic", *_TISSUE, -95.0, 1.5),
    ISCHIORECTAL_FAT: Tissue("ischiorectal_fat", "elastic", *_TISSUE, -100.0, 1.5),
    PERIPROSTATIC_FAT: Tissue("periprostatic_fat", "elastic", *_TISSUE, -60.0, 1.5),  # with venous plexus
    PELVIC_FAT: Tissue("pelvic_fat", "elastic", *_TISSUE, -95.0, 1.5),
    OBTURATOR_INTERNUS: Tissue("obturator_internus", "elastic", *_MUSCLE, 52.0, 0.8),
    LEVATOR_ANI: Tissue("levator_ani", "elastic", *_MUSCLE, 48.0, 0.8),
    GLUTEUS: Tissue("gluteus", "elastic", *_MUSCLE, 55.0, 0.8),
    PELVIC_FLOOR: Tissue("pelvic_floor", "elastic", *_MUSCLE, 48.0, 0.8),
    ILIOPSOAS: Tissue("iliopsoas", "elastic", *_MUSCLE, 52.0, 0.8),
    RECTUS_ABDOMINIS: Tissue("rectus_abdominis", "elastic", *_MUSCLE, 52.0, 0.8),
    RECTOPROSTATIC_FASCIA: Tissue("rectoprostatic_fascia", "elastic", *_WALL, 45.0, 0.8),
}

PELVIS_LABELS: dict[int, str] = {k: t.name for k, t in TISSUES.items()}

FAT_LABELS = (FAT, MESORECTAL_FAT, ISCHIORECTAL_FAT, PERIPROSTATIC_FAT, PELVIC_FAT)
MUSCLE_LABELS = (OBTURATOR_INTERNUS, LEVATOR_ANI, GLUTEUS, PELVIC_FLOOR, ILIOPSOAS, RECTUS_ABDOMINIS)
