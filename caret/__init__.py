"""caret: category-level 6D object pose estimation with a learned canonical coordinate system (CaRET).

The library behind the notebooks and ``python -m caret``. Modules, lowest first (a lower module never
imports a higher one):

* :mod:`caret.runtime`: smoke flag, device, seeds, paths.
* :mod:`caret.rotations`, :mod:`caret.geometry`: pure math on tensors.
* :mod:`caret.metrics`, :mod:`caret.losses`: ADD / ADD-S / AUC; PLoss, SLoss, CanonicalLoss, focal loss.
* :mod:`caret.race`: the rotation-representation race of notebook 01.
* :mod:`caret.viz`: figures; :mod:`caret.cli`: the command line.
"""

from caret.runtime import SMOKE, data_dir, device, repo_root, runs_dir

__version__ = "0.1.0"

__all__ = ["SMOKE", "data_dir", "device", "repo_root", "runs_dir", "__version__"]
