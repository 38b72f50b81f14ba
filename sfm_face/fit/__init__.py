"""`sfm-face fit`: one topology for every animal, a template fitted to the workspace's mesh (seed 001; docs/fit.md).

``rbf`` (the landmark morph) and ``nonrigid`` (E = E_dis + E_spring, sparse solves) are pure maths; ``template``
(the template and its landmark vertices) and ``landmarks`` (the scan's: given, triangulated, automatic) read the
inputs; ``stage`` is the stage (``run``) and its library form (``fit_mesh``); ``track`` follows a fit from instant to
instant and writes the glTF animation; ``frames`` is `fit --frames` (a dense cloud per rig instant, then the tracking).
"""

from sfm_face.fit.nonrigid import NonrigidConfig
from sfm_face.fit.rbf import Kernel
from sfm_face.fit.stage import STAGE, FitConfig, fit_mesh, run
from sfm_face.fit.template import SAMPLE, load_template

__all__ = ["SAMPLE", "STAGE", "FitConfig", "Kernel", "NonrigidConfig", "fit_mesh", "load_template", "run"]
