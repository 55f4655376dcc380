"""caret: category-level 6D object pose estimation with a learned canonical coordinate system (CaRET).

The library behind the notebooks and ``python -m caret``. Modules, lowest first (a lower module never
imports a higher one):

* :mod:`caret.runtime`: smoke flag, device, seeds, paths; :mod:`caret.io`: atomic writes; :mod:`caret.errors`.
* :mod:`caret.rotations`, :mod:`caret.geometry`: pure math on tensors.
* :mod:`caret.metrics`, :mod:`caret.losses`: ADD / ADD-S / AUC; PLoss, SLoss, CanonicalLoss, focal loss.
* :mod:`caret.shapes`, :mod:`caret.scenes`, :mod:`caret.dataset`, :mod:`caret.augment`: category meshes,
  pybullet scenes, the BOP-layout dataset, augmentation.
* :mod:`caret.blocks`, :mod:`caret.crops`, :mod:`caret.crop_rotation`, :mod:`caret.instances`: the network's parts
  (ResNet blocks, zoom-in crops, the crop branch, the class-agnostic instances).
* :mod:`caret.models`, :mod:`caret.decode`, :mod:`caret.train`, :mod:`caret.branch_training`: CaRET / CaRE / the
  baseline, decoding, training (and the crop branches trained alone).
* :mod:`caret.evaluate`: the thesis's tables for a checkpoint; :mod:`caret.quickstart`: the end-to-end first run.
* :mod:`caret.race`, :mod:`caret.canonical`, :mod:`caret.care`, :mod:`caret.ladder`: the experiments of notebooks
  01, 04 and 06 and of docs/training.md's rotation ladder; :mod:`caret.exercises`: the notebooks' exercise checks.
* :mod:`caret.viz`: figures; :mod:`caret.bench`: speed; :mod:`caret.cli`: the command line.
"""

from caret.runtime import SMOKE, data_dir, device, repo_root, runs_dir

__version__ = "0.1.0"

__all__ = ["SMOKE", "data_dir", "device", "repo_root", "runs_dir", "__version__"]
