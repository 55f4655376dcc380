"""Probe (docs/training.md, rows M): a centre-head model read with other centre peaks than
:func:`caret.instances.centre_peaks`'s defaults (threshold 0.1, window 5), set by ``THR`` and ``WIN``; the rest of
the line is ``python -m caret``'s. Research script, kept as it ran:

    THR=0.05 WIN=5 python docs/ladder/centre_peaks_sweep.py evaluate --checkpoint runs/M1_export.pt --data data/caret --splits val_known
"""

import functools
import os
import sys

import caret.instances
import caret.models
from caret.cli import main

peaks = dict(threshold=float(os.environ.get("THR", 0.1)), window=int(os.environ.get("WIN", 5)))
caret.models.centre_peaks = functools.partial(caret.instances.centre_peaks, **peaks)
sys.exit(main(sys.argv[1:]))
